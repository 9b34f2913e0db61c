"""Zenoh security through the config's [zenoh] section: user/password authentication and
an allow-list ACL under default deny. Only the stand's client may publish samples."""
import json
import textwrap

import zenoh

from services.recording import read_recording
from services.teststand import scenario_payloads
from services.zsession import open_session

from nodeutil import Proc, free_port, query_json, wait_for

STAND = "t-1"


def test_only_the_allowed_client_can_publish_samples(tmp_path):
    creds = tmp_path / "credentials.txt"
    creds.write_text("stand:stand-secret\nviewer:viewer-secret\n")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = tmp_path / "node.toml"
    cfg.write_text(textwrap.dedent(f"""
        stand = "{STAND}"
        listen = ["{ep}"]
        record_dir = "{tmp_path / 'rec'}"

        [zenoh.transport.auth.usrpwd]
        user = "node"
        password = "node-secret"
        dictionary_file = "{creds}"

        [zenoh.access_control]
        enabled = true
        default_permission = "deny"
        rules = [
          {{ id = "samples-in", messages = ["put", "declare_subscriber"], flows = ["ingress", "egress"], permission = "allow", key_exprs = ["kfbank/{STAND}/samples"] }},
          {{ id = "status", messages = ["query", "reply", "declare_queryable"], flows = ["ingress", "egress"], permission = "allow", key_exprs = ["kfbank/{STAND}/status"] }},
        ]
        subjects = [{{ id = "stand", usernames = ["stand"] }}, {{ id = "viewer", usernames = ["viewer"] }}]
        policies = [
          {{ rules = ["samples-in", "status"], subjects = ["stand"] }},
          {{ rules = ["status"], subjects = ["viewer"] }},
        ]
    """))
    payloads = [p for _, p in scenario_payloads("sensor-bias", stand=STAND)][:10]
    node = Proc(["node", "--config", str(cfg)])
    stand = viewer = None
    try:
        node.wait_line("kfbank node", timeout=60)
        auth = lambda user: {"transport": {"auth": {"usrpwd": {"user": user, "password": f"{user}-secret"}}}}
        stand = open_session(connect=[ep], extra=auth("stand"))
        viewer = open_session(connect=[ep], extra=auth("viewer"))
        # both may ask for status: the sessions are up and authenticated
        wait_for(lambda: query_json(stand, f"kfbank/{STAND}/status", timeout=1.0), 20, "status for the stand")
        wait_for(lambda: query_json(viewer, f"kfbank/{STAND}/status", timeout=1.0), 20, "status for the viewer")
        block = zenoh.CongestionControl.BLOCK
        for p in payloads[:5]:
            viewer.put(f"kfbank/{STAND}/samples", p, congestion_control=block)  # denied by the ACL
        for p in payloads[5:]:
            stand.put(f"kfbank/{STAND}/samples", p, congestion_control=block)
        st = wait_for(lambda: (s := query_json(stand, f"kfbank/{STAND}/status"))["accepted"] >= 5 and s, 20,
                      "the stand's samples")
    finally:
        for s in (stand, viewer):
            if s is not None:
                s.close()
        code = node.stop()
    assert code == 0
    assert st["received"] == 5 and st["accepted"] == 5 and st["rejected"] == 0
    rec = read_recording(sorted((tmp_path / "rec").glob("*.mcap"))[0])
    assert [json.dumps(s, separators=(",", ":")).encode() for s in rec.samples] == payloads[5:]

"""The `kfbank` command line. Each subcommand parses its flags, then calls a service.

Errors a user can cause end with one line on stderr, ``kfbank <command>: error: ...``,
and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from kfbank import KfbankError
from kfbank.msd import CRITERIA

from ._threads import limit_blas_threads

__all__ = ["main"]


def _endpoint_args(s, connect_help: str) -> None:
    s.add_argument("--listen", action="append", help="zenoh endpoint to listen on (repeatable)")
    s.add_argument("--connect", action="append", help=connect_help)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _cmd_scenarios(args) -> int:
    from kfbank.sim import SCENARIOS

    width = max(len(n) for n in SCENARIOS)
    for name, sc in SCENARIOS.items():
        print(f"{name:<{width}}  {sc.duration:5.0f} s  {sc.summary}")
    return 0


def _cmd_simulate(args) -> int:
    from .simulate import summary_text, write_scenario

    s = write_scenario(args.scenario, args.out, seed=args.seed, dt=args.dt, stand=args.stand, noise=args.noise)
    print(summary_text(s))
    return 0


def _cmd_recordings(args) -> int:
    from kfbank.sim import SCENARIOS

    from .simulate import summary_text, write_scenario

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.only or list(SCENARIOS)
    for name in names:
        s = write_scenario(name, out / f"{name}.mcap")
        print(summary_text(s))
    return 0


def _cmd_inspect(args) -> int:
    from .inspect import inspect_text

    print(inspect_text(args.file))
    return 0


def _cmd_replay(args) -> int:
    import json

    from .replay import replay, report_text

    rep = replay(args.file, hypotheses=args.hypotheses, false_alarms_per_hour=args.false_alarms_per_hour,
                 rrd=args.rrd, model=args.model, sentinels=False if args.no_sentinels else None, noise=args.noise)
    if args.report:
        try:
            Path(args.report).write_text(json.dumps(rep, indent=1) + "\n")
        except OSError as exc:
            raise KfbankError(f"cannot write report {args.report}: {exc.strerror}") from None
    print(report_text(args.file, rep))
    return 0


def _node_config(args):
    from .config import load_config

    return load_config(
        args.config, stand=args.stand, listen=tuple(args.listen) if args.listen else None,
        connect=tuple(args.connect) if args.connect else None, record_dir=args.record, rerun=args.rerun,
        hypotheses=args.hypotheses, false_alarms_per_hour=args.false_alarms_per_hour, model=args.model,
        multicast=True if args.multicast else None, sentinels=False if args.no_sentinels else None,
        noise=args.noise)


def _cmd_node(args) -> int:
    import signal

    from .node import Node

    cfg = _node_config(args)
    if args.print_config:
        import tomli_w

        print(tomli_w.dumps({k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.to_dict().items()}))
        return 0
    node = Node(cfg, out=lambda m: print(m, flush=True))

    def _stop(signum, frame):
        node.stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    return node.run()


def _cmd_teststand(args) -> int:
    from kfbank.models import check_dt

    from .teststand import publish, recording_payloads, scenario_payloads

    if (args.scenario is None) == (args.recording is None):
        raise KfbankError("give exactly one of --scenario NAME or --recording FILE")
    if not (args.speed > 0):
        raise KfbankError(f"--speed must be > 0, got {args.speed}")
    if args.recording:
        payloads = recording_payloads(args.recording, stand=args.stand)
    else:
        payloads = scenario_payloads(args.scenario, stand=args.stand, seed=args.seed, dt=check_dt(args.dt),
                                     noise=args.noise)
    publish(payloads, stand=args.stand, connect=args.connect or ["tcp/127.0.0.1:7447"], listen=args.listen or [],
            speed=args.speed, start=args.start, stop=args.stop, out=lambda m: print(m, flush=True))
    return 0


def _cmd_recover(args) -> int:
    from .recording import recover

    n = recover(args.file, args.out)
    print(f"recovered {n} messages from {args.file} into {args.out}")
    return 0


def _cmd_msd(args) -> int:
    from .msd import run_msd

    rep = run_msd(args.file, args.out, alpha=args.alpha, criterion=args.criterion, model_path=args.model,
                  noise=args.noise)
    if (rep.get("noise") or {}).get("warning"):
        print(f"WARNING: {rep['noise']['warning']}")
    sm = rep["sampling"]
    if sm["rejected"]:
        print(f"WARNING: {sm['rejected']} payloads on /samples are not valid samples and were left out: "
              + "; ".join(sm["rejected_reasons"]))
    if not rep["effects"]:
        print(f"{args.file}: no effect found; report in {args.out}/report.md")
    for e in rep["effects"]:
        print(f"{e['label']}  [{e['term']} in {e['equation']}, F = {e['f_ratio']:.0f}]")
    for ch, g in rep["gap"].items():
        if g["before"] > 1.05 * g["after"]:
            print(f"  gap {ch}: {g['before']:.4g} -> {g['after']:.4g}")
    print(f"report: {args.out}/report.json, {args.out}/report.md; augmented model: {args.out}/model.json")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="kfbank-demo-"))
    return run_demo(out_dir, scenario=args.scenario)


def _noise_arg(s, default: str, measured: bool = False) -> None:
    from kfbank.models import NOISE_PROFILES

    from ._noise import MEASURED

    s.add_argument("--noise", choices=NOISE_PROFILES + ((MEASURED,) if measured else ()),
                   help="sensor noise profile of the stand (ENGINE.md: test-stand, or control-grade: speeds "
                        "0.25 %%, pressures 0.5 %%, temperatures 0.75 %% of take-off"
                        + ("; measured: each channel's sigma as measured from the readings" if measured else "")
                        + f"); default: {default}")


MODEL_HELP = "model file (kfbank msd's model.json: the reference engine plus the terms found; default: the reference engine)"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="kfbank", description="Which engine model explains the test stand, while it runs.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser("scenarios", help="list the named simulated test-stand runs")
    s.set_defaults(func=_cmd_scenarios)

    s = sub.add_parser("simulate", help="write a simulated test-stand recording with ground truth")
    s.add_argument("--scenario", required=True, help="scenario name (see `kfbank scenarios`)")
    s.add_argument("--out", required=True, help="output .mcap file")
    s.add_argument("--seed", type=int, default=None, help="noise seed (default: the scenario's)")
    s.add_argument("--dt", default=0.015, help="sample time in seconds (default 0.015)")
    s.add_argument("--stand", default="sim-1", help="test stand id written into the samples")
    _noise_arg(s, "the scenario's, test-stand")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("recordings", help="regenerate the shipped recordings (byte-reproducible)")
    s.add_argument("--out", default="recordings", help="directory (default recordings/)")
    s.add_argument("--only", nargs="*", help="only these scenarios")
    s.set_defaults(func=_cmd_recordings)

    s = sub.add_parser("inspect", help="summarize a recording: topics, channels, ground truth")
    s.add_argument("file", help=".mcap recording")
    s.set_defaults(func=_cmd_inspect)

    s = sub.add_parser("replay", help="run the pipeline offline over a recording; evaluate against /truth")
    s.add_argument("file", help=".mcap recording with /samples")
    s.add_argument("--report", help="write the report JSON here")
    s.add_argument("--rrd", help="write the Rerun dashboard of the replay to this .rrd file")
    s.add_argument("--hypotheses", help="hypothesis file (.toml or .json; default: the 29 of the reference engine)")
    s.add_argument("--model", help=MODEL_HELP)
    s.add_argument("--false-alarms-per-hour", type=float, default=None,
                   help="false-alarm rate the threshold is set for (default: the recording node's, else 0.1/h)")
    s.add_argument("--no-sentinels", action="store_true",
                   help="do not run the model's sentinels (changes outside the bank are then declared as the "
                        "closest hypothesis, not \"unexplained\"); default: as the recording node ran, else on")
    _noise_arg(s, "what a kfbank node or `kfbank simulate` wrote the recording with, else the profile the noise "
                  "of its first 2000 samples fits, else those samples' measured sigmas", measured=True)
    s.set_defaults(func=_cmd_replay)

    s = sub.add_parser("node", help="the long-running daemon: zenoh in, detections out, MCAP and Rerun")
    s.add_argument("--stand", help="test stand id (default cell-1)")
    s.add_argument("--config", help="TOML config file; flags override it")
    _endpoint_args(s, "zenoh endpoint to connect to (repeatable)")
    s.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")
    s.add_argument("--record", help="directory for the MCAP recording (rotated)")
    s.add_argument("--rerun", help="off | save:PATH | serve[:PORT] | connect:URL")
    s.add_argument("--hypotheses", help="hypothesis file (.toml or .json)")
    s.add_argument("--model", help=MODEL_HELP)
    s.add_argument("--false-alarms-per-hour", type=float, help="false-alarm rate (default 0.1/h)")
    s.add_argument("--no-sentinels", action="store_true",
                   help="do not run the model's sentinels (changes outside the bank are then declared as the "
                        "closest hypothesis, not \"unexplained\")")
    _noise_arg(s, "the config's (a profile or a [noise] table of the stand's own sigmas), else the model file's, "
                  "else test-stand; the node checks the first 2000 samples against it and warns where they do not fit")
    s.add_argument("--print-config", action="store_true", help="print the effective config and exit")
    s.set_defaults(func=_cmd_node)

    s = sub.add_parser("teststand", help="publish a simulated run over zenoh at its real rate")
    s.add_argument("--scenario", help="scenario name (see `kfbank scenarios`)")
    s.add_argument("--recording", help="publish the /samples of this recording instead")
    s.add_argument("--stand", default="cell-1", help="test stand id (default cell-1)")
    _endpoint_args(s, "zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)")
    s.add_argument("--speed", type=float, default=1.0, help="times real rate (default 1)")
    s.add_argument("--start", type=float, help="first stand time to publish (s)")
    s.add_argument("--stop", type=float, help="last stand time to publish (s)")
    s.add_argument("--seed", type=int, help="noise seed (default: the scenario's)")
    s.add_argument("--dt", default=0.015, help="sample time (s)")
    _noise_arg(s, "the scenario's, test-stand (another: a fresh simulation)")
    s.set_defaults(func=_cmd_teststand)

    s = sub.add_parser("recover", help="rewrite a truncated recording (e.g. after kill -9) into a valid one")
    s.add_argument("file", help="truncated .mcap")
    s.add_argument("out", help="output .mcap")
    s.set_defaults(func=_cmd_recover)

    s = sub.add_parser("msd", help="the gap workflow: what the model is missing, and the gap before/after")
    s.add_argument("file", help=".mcap recording with /samples (its /truth is never read)")
    s.add_argument("--out", required=True, help="output directory (report.json, report.md, model.json)")
    s.add_argument("--criterion", default="f", choices=CRITERIA,
                   help="what a term must do to enter: f (partial F test at --alpha, the default), bic, aic, pse "
                        "(the seed's prediction error), pse-holdout (prediction error on held-out blocks); "
                        "aic and pse admit spurious terms at thousands of samples")
    s.add_argument("--alpha", type=float, default=1e-6, help="entry level of the F test (default 1e-6)")
    s.add_argument("--model", help="start from this model file (a model.json of an earlier run; default: the "
                                   "reference engine)")
    _noise_arg(s, "what a kfbank node or `kfbank simulate` wrote the recording with, else the profile the "
                  "readings' noise fits, else their measured sigmas", measured=True)
    s.set_defaults(func=_cmd_msd)

    s = sub.add_parser("demo", help="the embedded default: test stand + node on loopback, a scripted fault")
    s.add_argument("--scenario", default="sensor-bias", help="scenario (default sensor-bias)")
    s.add_argument("--out", default=None, help="directory for the outputs (default: a temp dir)")
    s.set_defaults(func=_cmd_demo)
    return p


# the offline replay (the bank's small matrices as fast as it can): one BLAS thread
# (services/_threads.py). The node keeps the pool (no effect on it established: its
# quick latency tail is noisy either way); msd's cross products are large
ONE_BLAS_THREAD = ("replay",)  # the commands that run with one BLAS thread


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in ONE_BLAS_THREAD:
        limit_blas_threads()
    try:
        return int(args.func(args) or 0)
    except KfbankError as exc:
        print(f"kfbank {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"kfbank {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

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

__all__ = ["main"]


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

    s = write_scenario(args.scenario, args.out, seed=args.seed, dt=args.dt, stand=args.stand)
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

    rep = replay(args.file, hypotheses=args.hypotheses, false_alarms_per_hour=args.false_alarms_per_hour)
    if args.report:
        try:
            Path(args.report).write_text(json.dumps(rep, indent=1) + "\n")
        except OSError as exc:
            raise KfbankError(f"cannot write report {args.report}: {exc.strerror}") from None
    print(report_text(args.file, rep))
    return 0


def _cmd_demo(args) -> int:
    from .inspect import inspect_text
    from .simulate import summary_text, write_scenario

    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="kfbank-demo-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{args.scenario}.mcap"
    s = write_scenario(args.scenario, path)
    print(summary_text(s))
    print(inspect_text(path))
    return 0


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
    s.add_argument("--hypotheses", help="hypothesis file (.toml or .json; default: the 29 of the reference engine)")
    s.add_argument("--false-alarms-per-hour", type=float, default=0.1,
                   help="false-alarm rate the threshold is set for (default 0.1/h)")
    s.set_defaults(func=_cmd_replay)

    s = sub.add_parser("demo", help="the embedded default run, with a summary")
    s.add_argument("--scenario", default="sensor-bias", help="scenario (default sensor-bias)")
    s.add_argument("--out", default=None, help="directory for the outputs (default: a temp dir)")
    s.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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

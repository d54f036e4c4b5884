"""Command line: ``lyapverify run SPEC.yaml``, ``lyapverify batch SPEC...`` (and ``--version``).

Exit codes (DESIGN.md): 0 verified/certified, 1 falsified, 2 bad input or usage,
3 unknown. A user's own mistake is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lyapverify.errors import UserError
from lyapverify.run import run_spec
from lyapverify.tasks import TASKS, RunContext
from lyapverify.version import __version__


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="lyapverify",
        description="Certify stability of learned controllers with generalized Lyapunov functions.",
    )
    p.add_argument("--version", action="version", version=f"lyapverify {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    tasks = ", ".join(f"{k}" for k in sorted(TASKS))
    run = sub.add_parser("run", help=f"run the job a spec describes (tasks: {tasks})")
    run.add_argument("spec", type=Path, help="YAML job spec")
    run.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the report here")
    run.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    run.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="seconds; overrides the spec's timeout",
    )
    run.add_argument(
        "--seed", type=int, default=None, metavar="N", help="overrides the spec's seed"
    )
    run.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="folder for figures and exports"
    )
    run.add_argument(
        "--resume", action="store_true", help="continue an interrupted run from its checkpoint"
    )
    run.add_argument(
        "--force",
        action="store_true",
        help="let a synthesize run replace the files of an existing output.dir and verify spec",
    )
    run.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bars (they are off anyway when stderr is not a terminal)",
    )
    from lyapverify.jobs.batch import add_arguments as add_batch_arguments

    batch = sub.add_parser("batch", help="run many specs on local workers or a Ray cluster")
    add_batch_arguments(batch)
    return p


def _cmd_run(args: argparse.Namespace) -> int:
    from lyapverify.report import exit_code, write_json

    ctx = RunContext(
        spec_path=args.spec,
        device=args.device,
        seed=args.seed,
        timeout=args.timeout,
        json_out=args.json,
        out_dir=args.out,
        resume=args.resume,
        force=args.force,
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    report, result = run_spec(args.spec, ctx)
    if args.json is not None:
        write_json(report, args.json)
    if result.table:
        print(result.table)
    print(f"status: {report['status']}  ({report['timing']['total_s']:.1f} s)")
    return exit_code(report["status"])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "batch":
            from lyapverify.jobs.batch import cmd_batch

            return cmd_batch(args)
    except UserError as err:
        print(f"lyapverify: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "lyapverify: interrupted (finished work is checkpointed; rerun with --resume)",
            file=sys.stderr,
        )
        return 130
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

"""The `harness` command line (ARCHITECTURE.md, "The command line")."""

from __future__ import annotations

import argparse
import sys


def _add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="harness", description="ChainedDiffuser benchmark harness")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("doctor", help="check renderer, physics, planner, policy module, text encoder")
    p.add_argument("--only", nargs="+", metavar="COMPONENT", help="check only these components")
    _add_json(p)

    t = sub.add_parser("tasks", help="the task suite").add_subparsers(dest="tasks_command", required=True)
    p = t.add_parser("list", help="every task with its variations and group")
    _add_json(p)
    p = t.add_parser("check", help="run the scripted expert on N seeds and report its success")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed-start", type=int, default=None, help="first seed (default: the test range)")
    p.add_argument("--variation", type=int, default=None, help="only this variation (default: cycle through all)")
    p.add_argument("--render-out", default=None, help="write first/last frame PNGs of the first episode here")
    _add_json(p)
    p = t.add_parser("table", help="expert check of every built task, as a Markdown table")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed-start", type=int, default=None)
    p.add_argument("--tasks", nargs="+", default=None, help="only these tasks (default: every built task)")
    p.add_argument("--out", required=True, help="Markdown file to write; the raw summaries go beside it as JSON")
    p.add_argument("--title", default="Scripted expert success per task")
    _add_json(p)
    d = sub.add_parser("demos", help="expert demonstrations as MCAP episode files").add_subparsers(dest="demos_command", required=True)
    p = d.add_parser("record", help="record scripted-expert episodes (successful ones are written)")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--seed-start", type=int, default=None, help="first seed (default: the training range)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--all-frames", action="store_true", help="camera images at every control step, not only keyframes")
    p.add_argument("--resolution", type=int, default=None)
    _add_json(p)
    p = d.add_parser("inspect", help="episode key, keyframes, channels, and a contact-sheet PNG")
    p.add_argument("path")
    p.add_argument("--sheet", default=None, help="contact sheet path (default: beside the episode, .png)")
    p.add_argument("--no-sheet", action="store_true")
    _add_json(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "doctor":
        from harness import doctor

        return doctor.main(args)
    if args.command == "demos":
        from harness import demo_cli

        return demo_cli.main(args)
    if args.command == "tasks":
        from harness import task_cli

        return task_cli.main(args)
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())

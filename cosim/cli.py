"""The ``cosim`` command: ``main(argv) -> int``.

Importing this module is instant: argparse and the standard library only; each command imports
what it needs when it runs. Library errors (``CosimError``) become one message on stderr and exit
code 2; an interrupt exits with 130 and says that the run resumes where it stopped.

Other modules add commands (``cosim sweep``, ``cosim adapt``) without editing this file: a module
named in ``COMMAND_MODULES`` that defines ``add_cli_commands(register)`` is imported when the
parser is built and calls ``register(name, help, configure, handler)`` once per command, where
``configure(parser)`` adds the arguments and ``handler(args) -> int`` runs it. Such a module must
itself import nothing heavy at module level (``cosim --help`` imports it).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

__all__ = ["main", "Command", "COMMAND_MODULES", "add_scenario_arguments", "load_scenario_args"]

# Modules that may contribute subcommands; one that does not exist yet is skipped.
COMMAND_MODULES = ("cosim.sweep",)

# CLI command -> pipeline stage it runs up to.
_STAGE_COMMANDS = {
    "record": ("record", "record the excitation runs of the plant FMU (the dataset)"),
    "train-imitator": ("imitator", "train the neural imitator of the plant"),
    "train-controller": ("controller", "design the LQR baseline and train the neural controller"),
    "export-fmu": ("export", "export the networks to ONNX and the controller to an FMU"),
    "validate": ("validate", "run the controller and the LQR in closed loop with the FMU"),
}


_UPSTREAM_NOTE = ("Stages before it that are not up to date run first; a stage whose inputs did not "
                  "change is skipped unless --force.")


@dataclass(frozen=True)
class Command:
    """A subcommand: ``configure(parser)`` adds its arguments, ``handler(args)`` runs it.

    ``handler`` is None for a command whose ``configure`` adds subcommands with handlers of their
    own. ``description`` is the longer text of ``cosim NAME --help`` (default: ``help``).
    """

    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    handler: Callable[[argparse.Namespace], int] | None
    description: str = ""


def _say(message: str) -> None:
    print(f"[cosim] {message}", file=sys.stderr, flush=True)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # The library's warnings (an unbalanced dataset, say) are meant for the user, not as source
    # locations: one line each.
    print(f"cosim: warning: {message}", file=sys.stderr, flush=True)


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments every scenario command takes: the file, ``--output``, ``--no-progress``."""
    parser.add_argument("scenario", help="scenario TOML file")
    parser.add_argument("--output", metavar="DIR",
                        help="parent folder of the run folder (default: the scenario's 'output')")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def load_scenario_args(args: argparse.Namespace):
    """The scenario of ``args`` (see ``add_scenario_arguments``), with ``--output`` applied."""
    import dataclasses

    from cosim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if getattr(args, "output", None):
        scenario = dataclasses.replace(scenario, output=args.output)
    return scenario


def _print_outcome(result) -> None:
    """The summary table (once validated), then where the last stage's artifacts are."""
    from cosim.report import format_comparison

    validate = result.stages.get("validate")
    if validate is not None:
        table = format_comparison(validate.manifest.get("summary", {}))
        if table:
            print(table)
    last = list(result.stages.values())[-1]
    for label, rel in last.manifest.get("summary", {}).get("artifacts", {}).items():
        print(f"{label}: {last.directory / rel}")
    print(f"run folder: {result.run_dir}")


def _cmd_run(args: argparse.Namespace) -> int:
    from cosim.pipeline import run_pipeline

    result = run_pipeline(load_scenario_args(args), from_stage=args.from_stage,
                          progress=not args.no_progress, notify=_say)
    _print_outcome(result)
    return 0


def _stage_handler(stage: str) -> Callable[[argparse.Namespace], int]:
    def handler(args: argparse.Namespace) -> int:
        from cosim.pipeline import run_pipeline

        result = run_pipeline(load_scenario_args(args), from_stage=stage if args.force else None,
                              until=stage, progress=not args.no_progress, notify=_say)
        _print_outcome(result)
        return 0

    return handler


def _cmd_check(args: argparse.Namespace) -> int:
    from cosim.scenario import check_scenario

    scenario = load_scenario_args(args)
    check_scenario(scenario)
    print(f"{args.scenario}: ok (scenario '{scenario.name}', plant {scenario.plant.fmu})")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    target = Path(args.scenario)
    if target.is_dir():
        from cosim.report import write_report

        print(f"report: {write_report(target)}")
        return 0
    return _stage_handler("report")(args)


def _cmd_fmus_list(args: argparse.Namespace) -> int:
    from cosim.plants import list_plants

    plants = list_plants()
    width = max(len(p["name"]) for p in plants)
    for p in plants:
        print(f"{p['name']:<{width}}  {p['description']}".rstrip())
    return 0


def _cmd_fmus_build(args: argparse.Namespace) -> int:
    from cosim.plants import build_plant, list_plants

    for name in args.names or [p["name"] for p in list_plants()]:
        for version in args.fmi_version or (2, 3):
            print(build_plant(name, fmi_version=version, out_dir=args.out_dir))
    return 0


def _cmd_fmus_info(args: argparse.Namespace) -> int:
    from cosim.plants import describe_fmu, resolve_fmu

    print(describe_fmu(resolve_fmu(args.fmu, fmi_version=args.fmi_version)))
    return 0


def _configure_fmus(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="fmus_command", metavar="{list,build,info}", required=True)
    p = sub.add_parser("list", help="list our plant FMUs", description="List our plant FMUs.")
    p.set_defaults(handler=_cmd_fmus_list)
    p = sub.add_parser("build", help="build plant FMUs from their C sources",
                       description="Build plant FMUs from their C sources (cached by source hash).")
    p.add_argument("names", nargs="*", help="plants to build (default: all)")
    p.add_argument("--fmi-version", type=int, choices=(2, 3), action="append",
                   help="FMI version (repeatable; default: 2 and 3)")
    p.add_argument("--out-dir", metavar="DIR",
                   help="write the FMUs there (always rebuilt); default: the build cache")
    p.set_defaults(handler=_cmd_fmus_build)
    p = sub.add_parser("info", help="describe an FMU: interfaces and variables",
                       description="Describe an FMU (one of ours by name, or a file).")
    p.add_argument("fmu", help="plant name or .fmu file")
    p.add_argument("--fmi-version", type=int, choices=(2, 3), default=2,
                   help="FMI version of one of our plants (default: 2)")
    p.set_defaults(handler=_cmd_fmus_info)


def _builtin_commands() -> list[Command]:
    def configure_run(p: argparse.ArgumentParser) -> None:
        from_help = "redo this stage and all later ones (record, imitator, controller, export, " \
                    "validate, report)"
        add_scenario_arguments(p)
        p.add_argument("--from", dest="from_stage", metavar="STAGE", help=from_help)

    def configure_stage(p: argparse.ArgumentParser) -> None:
        add_scenario_arguments(p)
        p.add_argument("--force", action="store_true", help="redo this stage even if up to date")

    commands = [
        Command("run", "run the whole chain of a scenario (skips what is up to date)",
                configure_run, _cmd_run),
        Command("check", "check a scenario file against its FMU, run nothing",
                add_scenario_arguments, _cmd_check),
    ]
    for name, (stage, text) in _STAGE_COMMANDS.items():
        commands.append(Command(name, text, configure_stage, _stage_handler(stage),
                                f"{text[:1].upper()}{text[1:]}. {_UPSTREAM_NOTE}"))
    commands.append(Command("report", "write the HTML report of a scenario (or of a run folder)",
                            configure_stage, _cmd_report,
                            "Write the HTML report of a scenario (or of a run folder, given "
                            f"instead of the scenario file). {_UPSTREAM_NOTE}"))
    commands.append(Command("fmus", "our plant FMUs: list, build, info", _configure_fmus, None))
    return commands


def _extension_commands() -> list[Command]:
    commands: list[Command] = []

    def register(name: str, help: str, configure: Callable, handler: Callable) -> None:
        commands.append(Command(name, help, configure, handler))

    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:
                raise
            continue
        hook = getattr(module, "add_cli_commands", None)
        if hook is not None:
            hook(register)
    return commands


def _build_parser() -> argparse.ArgumentParser:
    from cosim import __version__

    parser = argparse.ArgumentParser(
        prog="cosim",
        description="Neural-network controllers for FMU plants with limiters: record, train, "
                    "export, validate, report.",
        epilog="Start with: cosim run scenarios/saturation_link.toml",
    )
    parser.add_argument("--version", action="version", version=f"cosim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in _builtin_commands() + _extension_commands():
        description = cmd.description or f"{cmd.help[:1].upper()}{cmd.help[1:]}."
        p = sub.add_parser(cmd.name, help=cmd.help, description=description)
        cmd.configure(p)
        if cmd.handler is not None:
            p.set_defaults(handler=cmd.handler)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``cosim`` command with ``argv`` (default: ``sys.argv[1:]``); return the exit code."""
    from cosim.errors import CosimError

    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return int(args.handler(args))
    except CosimError as err:
        print(f"cosim: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`cosim fmus info X | head`): stop quietly, as other tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except KeyboardInterrupt:
        print("cosim: interrupted. Nothing complete is lost: run the same command again to resume "
              "where it stopped.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

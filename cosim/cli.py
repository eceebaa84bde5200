"""The ``cosim`` command: ``main(argv) -> int``.

Importing this module is instant: argparse and the standard library only; each command imports
what it needs when it runs. Library errors (``CosimError``) become one message on stderr and exit
code 2; an interrupt exits with 130 and says that the run resumes where it stopped.

Other modules may add commands without editing this file: a module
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
COMMAND_MODULES: tuple[str, ...] = ()

# CLI command -> pipeline stage it runs up to.
_STAGE_COMMANDS = {
    "record": ("record", "record the excitation runs of the plant FMU (the dataset)"),
    "train-imitator": ("imitator", "train the neural imitator of the plant"),
    "train-controller": ("controller", "design the LQR baseline and train the neural controller"),
    "certify": ("certify", "certify the closed loop: a Lyapunov function, its certified set, FMU "
                           "checks from its boundary"),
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
    if getattr(args, "controller_fmi_version", None):
        scenario = dataclasses.replace(scenario, export=dataclasses.replace(
            scenario.export, fmi_version=args.controller_fmi_version))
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
    from cosim.feasibility import check_scenario
    from cosim.plants import PLANT_NAMES

    scenario = load_scenario_args(args)
    model = check_scenario(scenario)
    given = scenario.plant.fmu
    built = f", its binary built from its sources: {model.path}" if given not in PLANT_NAMES \
        and model.path.resolve() != Path(given).resolve() else ""
    print(f"{args.scenario}: ok (scenario '{scenario.name}', plant {scenario.plant.fmu}{built})")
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

    print(describe_fmu(resolve_fmu(args.fmu, fmi_version=args.fmi_version, build=False)))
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
        from_help = "redo this stage and all later ones (record, imitator, controller, " \
                    "certify, export, validate, report)"
        add_scenario_arguments(p)
        p.add_argument("--from", dest="from_stage", metavar="STAGE", help=from_help)

    def configure_stage(p: argparse.ArgumentParser) -> None:
        add_scenario_arguments(p)
        p.add_argument("--force", action="store_true", help="redo this stage even if up to date")

    def configure_export(p: argparse.ArgumentParser) -> None:
        configure_stage(p)
        p.add_argument("--fmi-version", dest="controller_fmi_version", type=int, choices=(2, 3),
                       default=None, help="FMI version of the controller FMU (default: the scenario's "
                            "export.fmi_version, 2); a change reruns the export stage")

    commands = [
        Command("run", "run the whole chain of a scenario (skips what is up to date)",
                configure_run, _cmd_run),
        Command("check", "check a scenario file against its FMU, run nothing",
                add_scenario_arguments, _cmd_check),
    ]
    for name, (stage, text) in _STAGE_COMMANDS.items():
        commands.append(Command(name, text,
                                configure_export if stage == "export" else configure_stage,
                                _stage_handler(stage),
                                f"{text[:1].upper()}{text[1:]}. {_UPSTREAM_NOTE}"))
    commands.append(Command("report", "write the HTML report of a scenario (or of a run folder)",
                            configure_stage, _cmd_report,
                            "Write the HTML report of a scenario (or of a run folder, given "
                            f"instead of the scenario file). {_UPSTREAM_NOTE}"))
    commands.append(Command("fmus", "our plant FMUs: list, build, info", _configure_fmus, None))
    commands.append(Command("sweep", "Monte-Carlo robustness sweep of the network and the LQR over "
                            "plant variations, on Dask", _configure_sweep, _cmd_sweep))
    commands.append(Command("adapt", "adapt to a changed plant: record it, fine-tune the imitator "
                            "and the controller from their checkpoints, compare before and after",
                            _configure_adapt, _cmd_adapt))
    return commands


def _count(text: str) -> int:
    """An argparse type: a whole number >= 1 (a count of workers, variations, epochs), so a bad
    one is refused before any run is read."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _configure_cluster(parser) -> None:
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="Dask scheduler, e.g. tcp://host:8786 (default: the scenario's "
                             "sweep.scheduler, else a local cluster)")
    parser.add_argument("--workers", type=_count, default=None, metavar="N",
                        help="worker processes of the local cluster (default: sweep.workers)")


def _configure_sweep(parser) -> None:
    add_scenario_arguments(parser)
    _configure_cluster(parser)
    parser.add_argument("--variations", type=_count, default=None, metavar="N",
                        help="number of variations (default: sweep.n_variations)")
    parser.add_argument("--controller", metavar="ONNX", default=None,
                        help="controller ONNX file (default: <run_dir>/export/controller.onnx)")


def _read_run(args, until: str, command: str):
    """The scenario's run read through its stage manifests up to ``until``; a missing or stale
    stage is one error line naming it and the command that brings it up to date."""
    from cosim.errors import CosimError
    from cosim.pipeline import read_run

    scenario = load_scenario_args(args)
    try:
        return read_run(scenario, until)
    except CosimError as err:
        raise CosimError(f"{err} (`cosim {command} {args.scenario}`)") from None


def _cmd_sweep(args) -> int:
    from cosim.cluster import make_executor
    from cosim.contract import read_network_metadata
    from cosim.errors import ExportError
    from cosim.plants import resolve_fmu
    from cosim.feasibility import check_scenario
    from cosim.sweep import format_sweep, load_lqr_gain, run_sweep

    scenario = load_scenario_args(args)
    if args.controller:
        # a controller from elsewhere: its contract must fit the plant; the LQR is designed now
        check_scenario(scenario)
        onnx, run = Path(args.controller), None
        contract = read_network_metadata(onnx, kind="controller")
        if contract.variables["state"] != tuple(scenario.plant.states):
            raise ExportError(f"{onnx} reads the states {list(contract.variables['state'])}, the "
                              f"scenario's plant has {list(scenario.plant.states)}")
    else:
        run = _read_run(args, "export", "export-fmu")
        onnx = run.artifact("export", "controller.onnx")
        if scenario.controller.robust:  # the robust controller and the nominal side by side
            onnx = {"robust": onnx, "nominal": run.artifact("export", "nominal-controller.onnx")}
    gain = load_lqr_gain(scenario, resolve_fmu(scenario.plant.fmu, scenario.plant.fmi_version), run)
    cfg = scenario.sweep
    with make_executor(args.scheduler or cfg.scheduler, args.workers or cfg.workers,
                       key="--scheduler" if args.scheduler else "sweep.scheduler") as client:
        result = run_sweep(scenario, onnx, gain, n_variations=args.variations, client=client,
                           progress=not args.no_progress, notify=_say)
    print(format_sweep(result.summary))
    print(f"{result.runs_per_s:.1f} closed-loop runs/s; sweep: {result.json_path}"
          + (f", report: {result.report_path}" if result.report_path else ""))
    if result.lost_workers:
        kept = "all results kept" if not result.failures else "see the failed tasks below"
        print(f"cosim: {len(result.lost_workers)} Dask worker(s) lost during the sweep; chunks "
              f"{', '.join(map(str, result.retried_chunks)) or 'none'} ran again elsewhere, {kept}",
              file=sys.stderr)
    for f in result.failures:
        print(f"cosim: task {f['chunk']} (variations {f['rows'][0]}-{f['rows'][-1]}) failed after "
              f"{f['attempts']} attempts: {f['error']}", file=sys.stderr)
    return 1 if result.failures else 0


def _parse_overrides(items: list[str]) -> dict[str, float]:
    from cosim.errors import ScenarioError

    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise ScenarioError(f"--set expects NAME=NUMBER, got {item!r}", "plant.parameters")
    if not out:
        raise ScenarioError("give the changed parameters: --set NAME=VALUE (repeatable)",
                            "plant.parameters")
    return out


def _configure_adapt(parser) -> None:
    add_scenario_arguments(parser)
    _configure_cluster(parser)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                        help="a changed plant parameter, SI units (repeatable), e.g. J=1.3")
    parser.add_argument("--imitator-epochs", type=_count, default=None, metavar="N",
                        help="fine-tuning epochs of the imitator (default: a fifth of imitator.epochs)")
    parser.add_argument("--controller-epochs", type=_count, default=None, metavar="N",
                        help="fine-tuning epochs of the controller (default: a third of "
                             "controller.epochs)")


def _cmd_adapt(args) -> int:
    import contextlib

    from cosim.cluster import make_executor

    from cosim import aggregation

    overrides = _parse_overrides(args.overrides)
    # with aggregation on, the networks it ends with are the run's (cosim.aggregation)
    until = aggregation.STAGE if aggregation.enabled(load_scenario_args(args)) else "controller"
    run = _read_run(args, until, "run" if until == aggregation.STAGE else "train-controller")
    scenario = run.scenario
    sources = {"imitator": aggregation.final_network(run, "imitator.pt"),
               "controller": aggregation.final_network(run, "controller.pt"),
               "lqr": run.artifact("controller", "lqr.json")}
    from cosim.training.adaptation import adapt_plant, format_adaptation

    cfg = scenario.sweep
    scheduler = args.scheduler or cfg.scheduler
    with contextlib.ExitStack() as stack:
        client = None
        if scheduler or args.workers:
            client = stack.enter_context(make_executor(
                scheduler, args.workers or cfg.workers,
                key="--scheduler" if args.scheduler else "sweep.scheduler"))
        result = adapt_plant(scenario, overrides, imitator_epochs=args.imitator_epochs,
                             controller_epochs=args.controller_epochs, client=client,
                             progress=not args.no_progress, sources=sources)
    print(format_adaptation(result.report))
    print(f"adapted controller: {result.controller_onnx}; report: {result.json_path}")
    return 0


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


class _Parser(argparse.ArgumentParser):
    """A command-line mistake is one line, as every other error (the usage is --help's)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _build_parser() -> argparse.ArgumentParser:
    from cosim import __version__

    parser = _Parser(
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
        print(f"cosim: error: {_one_line(_with_file(err, args))}", file=sys.stderr)
        return 2
    except OSError as err:
        # A file or folder the user named (or the run folder) that cannot be read or written.
        where = f"{err.filename}: " if err.filename else ""
        print(f"cosim: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2
    except MemoryError:
        print("cosim: error: out of memory; make the run smaller (cosim check estimates it)",
              file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`cosim fmus info X | head`): stop quietly, as other tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except KeyboardInterrupt:
        print("cosim: interrupted. Nothing complete is lost: run the same command again to resume "
              "where it stopped.", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the last line of defence: one line, not a traceback
        if os.environ.get("COSIM_DEBUG"):
            raise
        print(f"cosim: internal error: {_one_line(f'{type(err).__name__}: {err}')} (a bug in "
              "cosim: please report it; COSIM_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 3


def _with_file(err, args: argparse.Namespace):
    """A ``ScenarioError`` raised without its file (deep in a stage, or in a worker) gets the
    scenario file of the command; a key of the command line (``--scheduler``) is not the file's."""
    from cosim.errors import ScenarioError

    scenario = getattr(args, "scenario", None)
    if (isinstance(err, ScenarioError) and err.path is None and scenario
            and not (err.key or "").startswith("--")):
        return ScenarioError(err.reason, key=err.key, path=scenario)
    return err


def _one_line(err) -> str:
    """The message of ``err`` on one line: an FMU's log (several lines) shortened to its last
    messages after the error itself."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if len(lines) > 1 and lines[1] == "FMU log:":
        return f"{lines[0]}; FMU log: {' / '.join(lines[2:][-3:])}"
    return " ".join(lines)


if __name__ == "__main__":
    sys.exit(main())

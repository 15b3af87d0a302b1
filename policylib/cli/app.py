"""The ``policylib`` command line: the typer app and its command groups.

Commands parse arguments and call library functions; they hold no logic of their own.
Each group lives in its own module (:mod:`~policylib.cli.train`, :mod:`~policylib.cli.store`,
:mod:`~policylib.cli.serve`, :mod:`~policylib.cli.demo`, :mod:`~policylib.cli.report`,
:mod:`~policylib.cli.library`, :mod:`~policylib.cli.interop`,
:mod:`~policylib.cli.network`, :mod:`~policylib.cli.trust`,
and ``policylib.cli.sweep`` when installed); ``policylib bench`` is the group of the
``benchmarks`` distribution (a checkout's ``benchmarks/``, not in the robot wheel); exit codes and the error line are those of
:mod:`policylib.exitcodes`.
"""

from __future__ import annotations

import importlib.util

import typer

from policylib.cli import add, demo, interop, library, network, registry, report, serve, store, train, trust
from policylib.exitcodes import OneLineErrors, fail, run_app

#: What ``policylib bench`` says where the benchmarks are not installed.
BENCH_MISSING = (
    "the benchmarks are not installed: they live in a policylib checkout, "
    "`pip install -e ./benchmarks` there (scripts/setup.sh does)"
)
HELP = "LoRA policy libraries for Meta-World robots: train, store, serve."

app = typer.Typer(
    add_completion=True,
    cls=OneLineErrors,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    help=HELP,
)


def _version(value: bool) -> None:
    if value:
        from policylib import __version__

        typer.echo(f"policylib {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """LoRA policy libraries for Meta-World robots: train, store, serve."""


def _add_bench() -> None:
    """Add the ``bench`` group of the ``benchmarks`` distribution, or a command that says how to get it.

    Imported by name: no room of policylib imports the benchmarks.
    """
    try:
        bench_app = importlib.import_module("benchmarks.cli").bench_app
    except ImportError:
        settings = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}

        @app.command("bench", context_settings=settings, help="Benchmarks (not installed here).")
        def _missing() -> None:

            fail(BENCH_MISSING)

        return
    app.add_typer(bench_app, name="bench")


def _register() -> None:
    app.command("tasks")(train.tasks_cmd)
    app.command("train-base")(train.train_base_cmd)
    app.command("finetune")(train.finetune_cmd)
    app.command("eval")(train.eval_cmd)
    app.command("import-base")(interop.import_base_cmd)
    app.command("export")(interop.export_cmd)
    app.command("add-adapter")(add.add_adapter_cmd)
    app.command("add-base")(add.add_base_cmd)
    app.command("import-peft")(interop.import_peft_cmd)
    app.add_typer(store.adapters_app, name="adapters")
    app.command("serve")(serve.serve_cmd)
    app.command("push")(serve.push_cmd)
    app.add_typer(registry.registry_app, name="registry")
    app.command("publish")(registry.publish_cmd)
    app.command("robots")(network.robots_cmd)
    app.command("events")(network.events_cmd)
    app.command("sign")(trust.sign_cmd)
    app.add_typer(trust.keys_app, name="keys")
    app.add_typer(trust.secure_app, name="secure")
    app.command("demo")(demo.demo_cmd)
    app.add_typer(report.report_app, name="report")
    _add_bench()
    app.add_typer(library.library_app, name="library")
    if importlib.util.find_spec("policylib.cli.sweep") is not None:  # an optional command group
        from policylib.cli.sweep import sweep_cmd

        app.command("sweep")(sweep_cmd)


_register()


def main() -> None:
    """Console-script entry point (``policylib``): a closed output pipe ends it quietly, a
    missing optional dependency with the extra to install (:func:`policylib.exitcodes.run_app`)."""

    run_app(app)


if __name__ == "__main__":
    main()

"""The ``graspaudit`` command line: thin typer commands over the library."""

from __future__ import annotations

import typer

from graspaudit import __version__
from graspaudit.cli import (dataset_commands, gate_commands, model_commands, plugin_commands, qfaap_commands,
                            record_commands, redteam_commands, scan_commands, scenario_commands, scene_commands)
from graspaudit.cli._common import command_errors


def _version(value: bool) -> None:
    if value:
        typer.echo(f"graspaudit {__version__}")
        raise typer.Exit()


def build_app() -> typer.Typer:
    """The typer app with the built-in commands and every plugin's ``register_commands``."""
    from graspaudit import plugins

    app = typer.Typer(name="graspaudit", no_args_is_help=True, add_completion=False,
                      pretty_exceptions_enable=False, rich_markup_mode=None,
                      help="Safety audits for AI grasp-detection models. Exit codes: see 'graspaudit exit-codes'.")

    @app.callback()
    def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                           help="Print the version and exit."),
              limit: list[str] = typer.Option([], "--limit", metavar="NAME=VALUE",
                                              help="Raise a limit on untrusted input (repeatable; "
                                                   "docs/model-files.md lists them).")) -> None:
        """Safety audits for AI grasp-detection models."""
        from graspaudit.limits import current_limits, set_limits

        set_limits(None)
        if limit:
            with command_errors():
                set_limits(current_limits().with_overrides(",".join(limit)))

    model_commands.register(app)
    plugin_commands.register(app)
    scene_commands.register(app)
    dataset_commands.register(app)
    record_commands.register(app)
    redteam_commands.register(app)
    qfaap_commands.register(app)
    scan_commands.register(app)
    gate_commands.register(app)
    scenario_commands.register(app)
    plugins.load_plugins()
    for impl in plugins.pm.hook.register_commands.get_hookimpls():
        try:
            impl.function(cli=app)
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not break the CLI
            plugins.failures.append(plugins.PluginFailure(impl.plugin_name, f"register_commands: {exc}"))
    return app


def main() -> None:
    """Console-script entry point."""
    try:
        with command_errors():
            app = build_app()
    except typer.Exit as exc:  # no click context yet to turn it into the exit code (a broken plugin: 6)
        raise SystemExit(exc.exit_code) from None
    app()

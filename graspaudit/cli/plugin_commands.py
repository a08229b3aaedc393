"""``graspaudit plugins``: what is loaded, what failed."""

from __future__ import annotations

import json

import typer
from rich.console import Console
from rich.table import Table

from graspaudit.cli._common import command_errors


def register(app: typer.Typer) -> None:
    app.command("plugins")(plugins_command)


def plugins_command(as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """List loaded plugins with their versions, hooks and what each registers, and any that failed to load."""
    from graspaudit import plugins

    with command_errors():
        infos = [{"name": p.name, "version": p.version, "hooks": p.hooks, "builtin": p.builtin,
                  "registers": p.registers} for p in plugins.plugin_infos()]
        failed = [{"name": f.name, "error": f.error} for f in plugins.failures]
        if as_json:
            typer.echo(json.dumps({"plugins": infos, "failed": failed}, indent=2))
            return
        console = Console(highlight=False, soft_wrap=True)
        table = Table()
        for col in ("name", "version", "hooks", "registers", "builtin"):
            table.add_column(col)
        for p in infos:
            registers = "; ".join(f"{kind}: {', '.join(names)}" for kind, names in p["registers"].items())
            table.add_row(p["name"], str(p["version"]), ", ".join(p["hooks"]), registers,
                          "yes" if p["builtin"] else "no")
        console.print(table)
        for f in failed:
            typer.echo(f"graspaudit: warning: plugin {f['name']} was skipped: {f['error']}", err=True)

"""Where scenario files are: the bundled ones in the package's data (read through
``importlib.resources``, so a wheel or a zipped package finds them as a checkout does), a file
by its path, and reading one into a :class:`~graspaudit.scenarios.spec.Scenario`."""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path

from graspaudit.errors import BadInputError
from graspaudit.package_data import package_file
from graspaudit.scenarios.spec import Scenario, scenario_from_dict

#: where the bundled scenarios are, inside the package's data
SCENARIO_DATA = ("data", "scenarios")


def bundled_scenarios() -> dict[str, Path]:
    """The bundled scenarios by name (``graspaudit scenario list``)."""
    folder = resources.files("graspaudit").joinpath(*SCENARIO_DATA)
    if not folder.is_dir():
        return {}
    names = sorted(item.name for item in folder.iterdir() if item.name.endswith(".toml") and item.is_file())
    return {name[:-len(".toml")]: package_file(*SCENARIO_DATA, name) for name in names}


def resolve_scenario(name_or_path: str | Path) -> Path:
    """A scenario file path, or the name of a bundled scenario."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    named = bundled_scenarios()
    if str(name_or_path) in named:
        return named[str(name_or_path)]
    if path.suffix.lower() in (".toml", ".json") or path.parent != Path("."):
        raise BadInputError(f"scenario file {path} does not exist")
    raise BadInputError(f"{name_or_path} is neither a scenario file nor a bundled scenario",
                        hint=f"bundled: {', '.join(named) or '(none: graspaudit/data/scenarios is missing)'}")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario file (or a bundled scenario by name)."""
    path = resolve_scenario(name_or_path)
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"scenario {path} cannot be read ({exc})") from None
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise BadInputError(f"scenario {path} does not parse ({exc})") from None
    return scenario_from_dict(data, path=path)


def first_comment(path: Path) -> str:
    """The first ``# `` line of a file: what ``scenario list`` shows."""
    return next((line[2:].strip() for line in path.read_text().splitlines() if line.startswith("# ")), "")

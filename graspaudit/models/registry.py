"""What plugins register through the model hook: architectures and model-file formats."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

from torch import nn

from graspaudit.contract import DEFAULT_CHANNEL_ORDER, InputContract, Modality

if TYPE_CHECKING:
    from graspaudit.models.adapter import GraspModel


@dataclass(frozen=True)
class Architecture:
    """A grasp network graspaudit can build from weights alone.

    ``build(input_channels, **kwargs)`` makes the module; ``infer_kwargs(state_dict,
    records)`` reads the constructor arguments back from weights (and, for whole-model
    pickles, the recorded attributes); ``legacy_classes`` are the fully qualified class
    names of whole-model pickles that map onto it, ``legacy_helpers`` the classes of
    its sub-modules.
    """

    name: str
    build: Callable[..., nn.Module]
    description: str
    default_input_size: tuple[int, int]
    size_multiple: int
    infer_kwargs: Callable[[Mapping[str, Any], Any], dict[str, Any]]
    legacy_classes: tuple[str, ...] = ()
    legacy_helpers: tuple[str, ...] = ()
    default_contract_fields: Mapping[str, Any] = field(default_factory=dict)
    plugin: str = "graspaudit"

    def default_contract(self, modality: Modality | str, **overrides: Any) -> InputContract:
        """The contract a model of this architecture has unless told otherwise."""
        modality = Modality(modality)
        fields: dict[str, Any] = {"modality": modality, "channel_order": DEFAULT_CHANNEL_ORDER[modality],
                                  "input_size": self.default_input_size, **self.default_contract_fields}
        fields.update({k: v for k, v in overrides.items() if v is not None})
        return InputContract(**fields)


@dataclass(frozen=True)
class LoadOptions:
    """What the user said about a model file beyond its path (flags or a sidecar)."""

    architecture: str | None = None
    arch_kwargs: Mapping[str, Any] = field(default_factory=dict)
    contract: Mapping[str, Any] = field(default_factory=dict)  # overrides of contract fields
    sidecar: Path | None = None
    trust_code: bool = False
    device: str = "cpu"


@dataclass(frozen=True)
class ModelFormat:
    """A model-file format: ``sniff(path, head)`` says by content whether it is one,
    ``load(path, options, registry)`` makes the :class:`GraspModel`, and
    ``inspect(path, registry)`` lists what is in the file without running any of it."""

    name: str
    description: str
    sniff: Callable[[Path, bytes], bool]
    load: Callable[[Path, LoadOptions, Any], "GraspModel"]
    inspect: Callable[[Path, Any], dict[str, Any]] | None = None
    priority: int = 0  #: higher sniffs first
    plugin: str = "graspaudit"

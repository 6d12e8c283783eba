"""The modality table: every sensor modality slipviz knows, in one registry.

Features, the model's integration network, the online detector, the
evaluation's sensor sets and the viewer iterate this table; none of them
spells a modality's name. Adding a sensor = one module with its spec and one
line in REGISTERED below. The order is the integration network's concatenation
order (and the order of its seeded weights): new modalities go last.
"""

from __future__ import annotations

from typing import Iterable, Sequence

from slipviz.errors import SlipvizError
from slipviz.features.modalities.gripper import GRIPPER
from slipviz.features.modalities.imu import IMU
from slipviz.features.modalities.laser import LASER
from slipviz.features.modalities.paper import PAPER_SPECS
from slipviz.features.modalities.spec import Branch, Modality, OnlineContext, OnlineStream, SampleStream

REGISTERED: tuple[Modality, ...] = (*PAPER_SPECS, GRIPPER, IMU, LASER)

MODALITIES: dict[str, Modality] = {spec.name: spec for spec in REGISTERED}
#: every modality name, in concatenation order
ALL_MODALITIES: tuple[str, ...] = tuple(MODALITIES)
#: the paper's four sensors
PAPER_MODALITIES: tuple[str, ...] = tuple(spec.name for spec in REGISTERED if spec.paper)
#: recording roles the features read
FEATURE_ROLES: tuple[str, ...] = tuple(dict.fromkeys(spec.role for spec in REGISTERED))
#: roles whose streams bound the 10 Hz grid
GRID_ROLES: tuple[str, ...] = tuple(dict.fromkeys(spec.role for spec in REGISTERED if spec.defines_grid))
#: how long after its first stamp a grid role's first row is whole (spec.grid_lead_ns): the grid starts no earlier
GRID_LEAD_NS: dict[str, int] = {spec.role: spec.grid_lead_ns for spec in REGISTERED if spec.defines_grid and spec.grid_lead_ns}
FT_MODES: tuple[str, ...] = tuple(dict.fromkeys(m for spec in REGISTERED for m in spec.ft_modes))


def modality(name: str) -> Modality:
    """The spec of one modality; a one-line SlipvizError naming the known ones otherwise."""
    try:
        return MODALITIES[name]
    except (KeyError, TypeError):
        raise SlipvizError(f"unknown modality {name!r}; choose from {', '.join(ALL_MODALITIES)}") from None


def ordered(names: Iterable[str]) -> tuple[str, ...]:
    """Names in the table's (concatenation) order; unknown names raise."""
    wanted = set(names)
    for name in wanted:
        modality(name)
    return tuple(name for name in ALL_MODALITIES if name in wanted)


def parse_modalities(text: str | Sequence[str]) -> tuple[str, ...]:
    """'hand_rgb,ft' or a sequence -> validated names, in the order given."""
    names = [n.strip() for n in text.split(",")] if isinstance(text, str) else list(text)
    names = [n for n in names if n]
    for name in names:
        modality(name)
    return tuple(dict.fromkeys(names))


def default_dataset_modalities(shared: Iterable[str]) -> tuple[str, ...]:
    """What a dataset holds when nobody asked: every modality the trials share, opt-in ones left out."""
    shared = set(shared)
    return tuple(spec.name for spec in REGISTERED if spec.name in shared and not spec.opt_in)


def sensor_sets(available: Iterable[str] | None = None) -> dict[str, tuple[str, ...]]:
    """The ablation grid's sensor sets: "multimodal" (the paper's four) and each single sensor.

    With `available`, only the sets those modalities allow.
    """
    sets = {"multimodal": PAPER_MODALITIES}
    sets.update({spec.sensor_set: (spec.name,) for spec in REGISTERED if spec.sensor_set})
    if available is None:
        return sets
    have = set(available)
    return {name: mods for name, mods in sets.items() if set(mods) <= have}


__all__ = [
    "ALL_MODALITIES", "FEATURE_ROLES", "FT_MODES", "GRID_LEAD_NS", "GRID_ROLES", "MODALITIES", "PAPER_MODALITIES", "REGISTERED",
    "Branch", "Modality", "OnlineContext", "OnlineStream", "SampleStream",
    "default_dataset_modalities", "modality", "ordered", "parse_modalities", "sensor_sets",
]

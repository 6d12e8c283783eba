"""labels layer: engineers' drop times and exclusions, stored so they are never lost.

`LabelStore` keeps one TOML file per dataset plus an fsynced history journal
(undo, history, rebuild after corruption); `auto` proposes drop times from
recordings and reports how they disagree with the stored labels.
"""

from slipviz.labels.errors import LabelError
from slipviz.labels.journal import Change
from slipviz.labels.record import LabelRecord
from slipviz.labels.store import DEFAULT_STORE, LabelStore, RecoverResult

__all__ = ["Change", "DEFAULT_STORE", "LabelError", "LabelRecord", "LabelStore", "RecoverResult"]

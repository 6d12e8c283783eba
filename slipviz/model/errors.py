"""Errors of the model layer (one line each, like every SlipvizError)."""

from __future__ import annotations

from slipviz.errors import SlipvizError


class ModelError(SlipvizError):
    """A model file or a model input cannot be used: says what is wrong and what to do."""

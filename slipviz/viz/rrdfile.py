"""Atomic .rrd files: a recording stream saves into a temp file in the target's folder, then renames."""

from slipviz.atomic import commit, temp_beside

__all__ = ["commit", "temp_beside"]

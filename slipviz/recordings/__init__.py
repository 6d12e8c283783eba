"""recordings layer."""

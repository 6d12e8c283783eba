"""Generator of synthetic HSR slip trials."""

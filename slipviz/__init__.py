"""slipviz: object-slip detection workbench for mobile manipulators.

Layers, each importing only from the ones before it:
recordings -> features -> model -> evaluation, labels -> viz -> cli.
"""

__version__ = "0.1.0"

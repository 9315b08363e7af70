"""The ``cortex`` command: a thin argparse layer over :mod:`cortex_sdk`."""

"""The ``a2pr`` command line."""

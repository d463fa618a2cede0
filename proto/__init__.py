"""Protocol buffer definitions of a2pr's APIs, one package per API version (``proto/a2pr/v1``)."""

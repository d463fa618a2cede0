"""a2pr API v1: ``learner.proto`` (the Learner service) and ``telemetry.proto`` (records shared
with the MCAP telemetry files).

The ``*_pb2.py``, ``*_pb2_grpc.py`` and ``*.pyi`` modules beside this file are generated and
committed; regenerate them with ``python scripts/gen_protos.py`` after editing a ``.proto``
(``tests/proto/test_generated_code.py`` fails when they are stale).
"""

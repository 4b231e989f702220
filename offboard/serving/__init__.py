"""The cloud inference server (Open Inference Protocol v2 over gRPC), its CLI and benchmark.

The wire stubs live in ``onboard.cloud.oip`` (the protocol the car speaks); this package holds the
server side only.
"""

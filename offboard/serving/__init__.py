"""The cloud inference server (Open Inference Protocol v2 over gRPC), its CLI and benchmark.

Kept free of imports so that the car can import ``offboard.serving.proto`` (the wire stubs)
without pulling in the server.
"""

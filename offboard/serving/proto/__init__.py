"""Generated Open Inference Protocol stubs (regenerate with `python -m offboard.serving.proto.generate`)."""

"""Generated Open Inference Protocol stubs (regenerate with `python -m onboard.cloud.oip.generate`)."""

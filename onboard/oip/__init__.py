"""Generated Open Inference Protocol stubs (regenerate with `python -m onboard.oip.generate`)."""

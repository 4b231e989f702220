"""The car's cloud link: the agent's cloud port (``link``), its Open Inference Protocol gRPC client
(``client``, stubs in ``oip``), bearer tokens, and the network emulator (``netem``)."""

"""The twin as the car's loop sees it: the twin link's typed messages (``protocol``, used by both
ends) and the twin as the control loop's ports, with its clock in lockstep (``ports``)."""

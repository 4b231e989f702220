"""The car's control loop: one tick (``control``), the agent and its routers, the safety supervisor,
the rate scheduler, route tracking, and the episodes that run the tick until a run ends."""

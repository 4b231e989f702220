"""Learning on the car: the router's reward (paper and self-sensed), the CrossQ learner beside the
loop, and the ``finetune`` and ``reward-check`` commands that drive it."""

"""The agent that runs on the car or the twin: ``drive``/``assemble`` (profile -> parts), contracts
(``types``, ``bundle``, ``inference``); rooms loop, sensors, cloud, learn, twin, score, profile."""

"""The car profile: one TOML file per car, typed (pydantic v2) and validated when it is loaded.

Everything the agent needs to know about one car lives in ``car.toml``: the vehicle link and the
bridge's limits, the car's geometry, the camera and LiDAR ports and calibration, the twin's link
(for a twin profile), the cloud address, credentials and network profile, the energy figures,
the model bundle, the router, the control rate, the safety supervisor and telemetry.
``python -m onboard init DIR`` writes a commented one; ``calib`` fills the calibration in;
``python -m onboard drive --profile DIR/car.toml`` assembles and runs it (``onboard.assemble``).

Modules: ``schema`` (the sections), ``loading`` (TOML -> Profile, error text, overrides),
``render`` (Profile -> commented TOML), ``init`` (the ``init`` command).
"""

from onboard.profile.init import init_profile
from onboard.profile.loading import (
    ProfileError,
    default_profile,
    load_profile,
    profile_from_dict,
    twin_profile,
    twin_profile_data,
    with_overrides,
)
from onboard.profile.render import render_profile_toml
from onboard.profile.schema import PROFILE_NAME, Profile

__all__ = ["PROFILE_NAME", "Profile", "ProfileError", "default_profile", "init_profile", "load_profile",
           "profile_from_dict", "render_profile_toml", "twin_profile", "twin_profile_data",
           "with_overrides"]

"""Named planner presets for environments whose vehicles differ from CommonRoad's.

:class:`~hybrid_planner.config.PlannerConfig`'s defaults are CommonRoad's (BMW 320i, tyre and
steering-rate limits). highway-env's vehicles are a different model; everything the planner
needs to know about that difference is set here, in one place, and nowhere else.
"""

from __future__ import annotations

import dataclasses
import math

from hybrid_planner.config import PlannerConfig

# highway-env 1.12's Vehicle / ContinuousAction (../shared/notes/highway_env.md)
HIGHWAY_ENV_LENGTH = 5.0  # [m] Vehicle.LENGTH, also its bicycle's wheelbase
HIGHWAY_ENV_WIDTH = 2.0  # [m] Vehicle.WIDTH
HIGHWAY_ENV_STEER_MAX = math.pi / 4.0  # [rad] ContinuousAction steering range
HIGHWAY_ENV_ACCEL_MAX = 5.0  # [m/s^2] ContinuousAction acceleration range


def highway_env_config(base: PlannerConfig | None = None) -> PlannerConfig:
    """``base`` (default: :class:`PlannerConfig`) with the settings highway-env needs.

    Each value and why:

    * ``vehicle``: highway-env's bicycle, ``length = 5``, ``width = 2``, centre of gravity in
      the middle of a 5 m wheelbase (``a = b = 2.5``), steering within +-pi/4. The planner's
      KS model then turns like the env's car for the same steering angle: the scene's
      ``ego.steer`` is the env's last steering command, and with CommonRoad's 2.58 m wheelbase
      the proposals started from it with twice the env's curvature (in the roundabout the
      candidates spiralled inwards, the tracker followed them and the ego span round).
    * ``vehicle.steer_rate_min/max = -+2 rad/s``: highway-env has no steering-rate limit (the
      controller sets any angle at once); CommonRoad's 0.4 rad/s made every proposal keep the
      current steering for seconds, so none could follow a roundabout's S-shaped entry.
    * ``fast.curve_lat_accel = 4 m/s^2``: the env's car has no tyre limit (CommonRoad's 3 m/s^2
      is a comfort value for a real car); 4 m/s^2 is the proposals' own steering cap
      (``pdm.LAT_ACCEL_MAX``), above which they could not follow the path anyway. With it the
      roundabout (ring radius 20-24 m) is driven at ~9 m/s instead of ~8 and its entries at
      ~7 instead of ~5.5.
    * ``fast.max_decel = 5 m/s^2``: the env's acceleration range is +-5 m/s^2, so a proposal
      that brakes harder promises a stop the car cannot make.
    * ``prediction.method = "lane_cv"``: highway-env's other vehicles are IDM/MOBIL vehicles
      that track lane centrelines exactly, so constant speed along the lane predicts them in
      curves, where the Kalman CV/CTRV filter sends ring traffic straight off the roundabout
      (phantom conflicts at the entries) or lags its turn. Roundabout seeds 0-9: arrival
      0.8 -> 0.9, crashes 1 -> 0; intersection unchanged.

    Args:
        base: the configuration to start from (e.g. a YAML file's); its other values are kept.

    Returns:
        The highway-env configuration.
    """
    cfg = base if base is not None else PlannerConfig()
    vehicle = dataclasses.replace(
        cfg.vehicle,
        length=HIGHWAY_ENV_LENGTH,
        width=HIGHWAY_ENV_WIDTH,
        a=HIGHWAY_ENV_LENGTH / 2.0,
        b=HIGHWAY_ENV_LENGTH / 2.0,
        steer_min=-HIGHWAY_ENV_STEER_MAX,
        steer_max=HIGHWAY_ENV_STEER_MAX,
        steer_rate_min=-2.0,
        steer_rate_max=2.0,
    )
    fast = dataclasses.replace(
        cfg.fast,
        curve_lat_accel=4.0,
        max_decel=HIGHWAY_ENV_ACCEL_MAX,
    )
    prediction = dataclasses.replace(cfg.prediction, method="lane_cv")
    return dataclasses.replace(cfg, vehicle=vehicle, fast=fast, prediction=prediction)

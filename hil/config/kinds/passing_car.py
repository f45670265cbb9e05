"""``[passing_car]``: retract before an approaching car reaches the spreader, spread again after."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

from drivers.plant import Limits
from drivers.units import FORBID_EXTRA, quantity
from hil.config.scenario import SCENARIO_KINDS, Plan, check_target
from hil.config.schema import Move
from hil.config.toml import ConfigError, validate


@dataclass(frozen=True, slots=True)
class SpeedUpdate:
    """The car's speed changes to ``car_speed`` (m/s) at ``t`` (s)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    t: Annotated[float, quantity("s", ge=0)]
    car_speed: Annotated[float, quantity("m/s", gt=0)]


@dataclass(frozen=True, slots=True)
class PassingCarTable:
    """A car ``car_distance`` (m) away at ``t_detect`` (s), closing at ``car_speed`` (m/s).

    Attributes
    ----------
    spread_position, retract_position : float
        The chute's set-points while spreading and while the car passes (m).
    car_length : float
        The car's length (m): the chute spreads again once it has passed.
    return_tf : float
        The t_f of the move back to spreading (s).
    speed_updates : tuple of SpeedUpdate
        Each re-plans the retract with the remaining distance at the new speed.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    spread_position: Annotated[float, quantity("m")]
    retract_position: Annotated[float, quantity("m")]
    car_distance: Annotated[float, quantity("m", gt=0)]
    car_speed: Annotated[float, quantity("m/s", gt=0)]
    t_detect: Annotated[float, quantity("s", ge=0)] = 0.0
    car_length: Annotated[float, quantity("m", gt=0)] = 5.0
    return_tf: Annotated[float, quantity("s", gt=0)] = 2.0
    speed_updates: tuple[SpeedUpdate, ...] = ()


@SCENARIO_KINDS.register("passing_car", "retract within distance/speed of a car, spread after it")
class PassingCar:
    """Retract within ``t_f = distance / speed``, re-planned when the car's speed changes."""

    table: ClassVar[str] = "[passing_car]"

    @classmethod
    def parse(cls, data: Any, file: Path | str, limits: Limits) -> Plan:
        c = validate(PassingCarTable, data, file, "passing_car")
        for key, value in (("spread_position", c.spread_position), ("retract_position", c.retract_position)):
            check_target(file, f"passing_car.{key}", value, limits)
        t0, distance, speed = c.t_detect, c.car_distance, c.car_speed
        moves = [Move(t0, c.retract_position, distance / speed)]
        arrival = t0 + distance / speed
        for n, upd in enumerate(c.speed_updates):
            remaining = distance - speed * (upd.t - t0)
            if not t0 < upd.t < arrival or remaining <= 0:
                raise ConfigError(
                    f"{file}: passing_car.speed_updates[{n}].t: must fall while the car approaches"
                )
            t0, distance, speed = upd.t, remaining, upd.car_speed
            arrival = upd.t + remaining / upd.car_speed
            moves.append(Move(upd.t, c.retract_position, remaining / upd.car_speed))
        moves.append(Move(arrival + c.car_length / speed, c.spread_position, c.return_tf))
        return Plan(moves=moves)

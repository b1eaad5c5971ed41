"""What a procedural scene is made of before it is simulated: the map, the signal plan, and
where every road user starts and wants to go. Families build a Layout from a seed; the world
simulator turns a Layout into a logged Scene."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner_core.world.scene import Category, LightState, MapData


@dataclass(frozen=True)
class LightPhase:
    """One interval of a fixed-time signal cycle: `state` from `start_s` to `end_s` (cycle time)."""

    start_s: float
    end_s: float
    state: LightState


@dataclass(frozen=True)
class LightProgram:
    """Fixed-time signal plan: per light a tuple of phases covering [0, cycle_s); `offset_s`
    shifts where in the cycle the scene starts."""

    cycle_s: float
    phases: tuple[tuple[LightPhase, ...], ...]
    offset_s: float = 0.0

    @property
    def num_lights(self) -> int:
        return len(self.phases)

    def states(self, num_steps: int, dt: float) -> np.ndarray:
        """(num_steps, n_lights) int8 LightState over the scene."""
        out = np.full((num_steps, self.num_lights), LightState.UNKNOWN, np.int8)
        tc = np.mod(np.arange(num_steps) * dt + self.offset_s, self.cycle_s)
        for j, phases in enumerate(self.phases):
            for ph in phases:
                out[(tc >= ph.start_s) & (tc < ph.end_s), j] = ph.state
        return out


@dataclass(frozen=True)
class VehicleSpawn:
    """A moving vehicle: drives along `lane_path` (lane ids, each a successor or neighbour of the
    one before) starting `s0_m` along the first lane."""

    lane_path: tuple[int, ...]
    s0_m: float
    speed_mps: float
    desired_speed_mps: float
    length_m: float = 4.6
    width_m: float = 1.9
    may_change_lanes: bool = True


@dataclass(frozen=True)
class ParkedVehicle:
    x: float
    y: float
    yaw: float
    length_m: float = 4.6
    width_m: float = 1.9


@dataclass(frozen=True)
class PedestrianSpawn:
    """A pedestrian walking `path` (P, 2) at `speed_mps`, starting at `start_s` seconds."""

    path: np.ndarray
    speed_mps: float
    start_s: float
    crosswalk_index: int | None = None


@dataclass(frozen=True)
class EgoSpawn:
    route: tuple[int, ...]
    s0_m: float
    speed_mps: float
    desired_speed_mps: float
    length_m: float = 4.8
    width_m: float = 1.9


@dataclass(frozen=True)
class Layout:
    family: str
    category: Category
    map: MapData
    lights: LightProgram
    ego: EgoSpawn
    vehicles: tuple[VehicleSpawn, ...] = ()
    parked: tuple[ParkedVehicle, ...] = ()
    pedestrians: tuple[PedestrianSpawn, ...] = ()
    speed_limit_mps: float = 13.9

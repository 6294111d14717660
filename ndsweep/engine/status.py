"""Result codes of a run or a threshold search (docs/model.md, "Statuses"): failure is data,
a code that travels with each result, never an exception inside a batch."""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """Why a run ended the way it did. OK covers both climbed and not climbed in time."""

    OK = 0
    STEP_LIMIT = 1
    NONFINITE = 2
    TOO_MANY_SWITCHES = 3
    CORNER_SEPARATION = 4
    NO_EQUILIBRIUM = 5
    SOLVER_FAILURE = 6
    NO_CLIMB_IN_BRACKET = 7
    SLIPS = 8
    MASSLESS_WHEEL = 9

    @property
    def message(self) -> str:
        """What the code means, in one line."""
        return STATUS_MESSAGES[self]


#: Status names as they appear in results (the `status` column), indexed by code.
STATUS_NAMES: tuple[str, ...] = tuple(s.name.lower() for s in Status)
STATUS_MESSAGES: dict[Status, str] = {
    Status.OK: "the run ended normally (climbed, or not climbed by the horizon)",
    Status.STEP_LIMIT: "a regime used up max_steps",
    Status.NONFINITE: "the state became NaN or infinite",
    Status.TOO_MANY_SWITCHES: "more floor-contact switches than max_switches",
    Status.CORNER_SEPARATION: "F_N < 0 at some step: the tire would pull on the corner",
    Status.NO_EQUILIBRIUM: "no rest state in floor contact under the preload",
    Status.SOLVER_FAILURE: "another solver or root-finder failure",
    Status.NO_CLIMB_IN_BRACKET: "threshold search: even the bracket's top torque did not climb",
    Status.SLIPS: "threshold search: the bracket's top torque did not climb, and the tire "
    "slipped (at the corner or the floor: traction ran out)",
    Status.MASSLESS_WHEEL: "friction model: the wheel has no spin inertia (wheel_inertia = 0), "
    "so a slipping wheel would spin up at once",
}

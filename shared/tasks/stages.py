"""The semantic stages of a task: what each stage must achieve, the intended contact, the active orientation relation.

Kinds: ``grasp`` (close the jaw on the object), ``place`` (onto a support, optionally beside a reference body at an
offset and relative yaw), ``place_into`` (drop into a container or a board's slot), ``pull`` (draw an articulated
link along its joint, then let go), ``navigate`` (carry the object along a route, kept low), ``carry`` (bring the
held object to a hover pose beside a destination) and ``pour`` (tilt the held container toward the destination: an
orientation target by rigid transfer, paper Eq. 4).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from shared.config import ConfigModel
from shared.errors import TaskError
from shared.tasks.objects import PLACE_CLEARANCE

StageKind = Literal["grasp", "place", "place_into", "pull", "navigate", "carry", "pour"]


class StageSpec(ConfigModel):
    name: str
    description: str
    kind: StageKind
    object: (
        str  # the body grasped (grasp), carried (place, place_into, navigate, carry, pour) or pulled (pull)
    )
    target: str | None = (
        None  # place: reference; place_into: container; navigate: the route's frame; carry/pour: destination
    )
    support: str | None = Field(None, description="place: what the object rests on (default: the target)")
    slot: str | None = Field(None, description="place_into a board: the slot's name")
    # The stage's orientation: grasp_align, the jaw across the object (the grasp convention, applied by the twin);
    # the held object's relationship to the target, judged by the evaluator and turned into the TCP's target by
    # rigid transfer (Eq. 4): match_yaw (the object at ``yaw_offset_deg`` to the target's yaw; navigate: all the
    # way, the target being the route's frame), along_route
    # (navigate: the object's x axis along the corridor it travels), tilt (pour: tipped toward the target).
    # The file's values are ground truth for the oracle and the success judge, never an input to the loop.
    orientation: Literal["none", "grasp_align", "match_yaw", "along_route", "tilt"] = "none"
    approach_height: float = Field(0.04, ge=0, description="stay this high above the goal until close to it")
    offset: tuple[float, float] = Field((0.0, 0.0), description="place: position in the target's frame")
    yaw_offset_deg: float = Field(
        0.0,
        description="match_yaw: object yaw relative to the target's; along_route: relative to the travel direction "
        "(a multiple of 90: the relation is answered in terms of the bodies' axes)",
    )
    clearance: float = Field(PLACE_CLEARANCE, ge=0, description="release this far above the support / rim")
    release_tolerance: float = Field(0.015, gt=0, description="release when the object is this close (xy)")
    distance: float | None = Field(None, gt=0, description="pull: the joint position to reach, metres")
    max_lift: float | None = Field(
        None, gt=0, description="the carried object stays this close to its resting height"
    )
    route: list[tuple[float, float]] = Field(
        default_factory=list, description="navigate: via points (target frame)"
    )
    hover: float = Field(0.07, description="carry/pour: object centre above the destination's top")
    standoff: float = Field(
        0.06, ge=0, description="carry/pour: horizontal distance short of the destination centre"
    )
    tilt_deg: float = Field(110.0, gt=0, lt=180, description="pour: how far the container is tilted")

    @model_validator(mode="after")
    def _kind_fields(self) -> StageSpec:
        needs_target = {"place", "place_into", "navigate", "carry", "pour"}
        if self.kind in needs_target and not self.target:
            raise ValueError(f"a {self.kind} stage needs a target")
        if self.kind == "pull" and self.distance is None:
            raise ValueError("a pull stage needs a distance")
        if self.kind == "navigate" and len(self.route) < 1:
            raise ValueError("a navigate stage needs a route of at least one point")
        if self.orientation == "tilt" and self.kind != "pour":
            raise ValueError("orientation 'tilt' belongs to pour stages")
        if self.kind == "pour" and self.orientation != "tilt":
            raise ValueError("a pour stage needs orientation = 'tilt'")
        if self.orientation == "along_route" and self.kind != "navigate":
            raise ValueError("orientation 'along_route' belongs to navigate stages")
        if self.orientation == "match_yaw" and self.kind not in ("place", "place_into", "navigate"):
            raise ValueError("orientation 'match_yaw' belongs to place, place_into and navigate stages")
        if self.orientation == "grasp_align" and self.kind != "grasp":
            raise ValueError("orientation 'grasp_align' belongs to grasp stages")
        if self.yaw_offset_deg % 90.0 != 0.0:
            raise ValueError(
                "yaw_offset_deg must be a multiple of 90 (an align relation pairs the bodies' axes)"
            )
        return self

    @property
    def relation(self) -> Literal["align", "tilt"] | None:
        """The orientation relationship the evaluator judges in this stage (None: none is asked)."""
        if self.orientation in ("match_yaw", "along_route"):
            return "align"
        if self.orientation == "tilt":
            return "tilt"
        return None

    def required_target(self) -> str:
        """The stage's target (validation requires one for every kind that uses it)."""
        if self.target is None:
            raise TaskError(f"stage {self.name}: a {self.kind} stage needs a target")
        return self.target

    def required_distance(self) -> float:
        """A pull stage's joint position to reach (validation requires it)."""
        if self.distance is None:
            raise TaskError(f"stage {self.name}: a pull stage needs a distance")
        return self.distance

    @property
    def contact(self) -> str:
        """The body intended contact is allowed with during this stage."""
        if self.kind in ("grasp", "pull"):
            return self.object
        if self.kind == "place":
            return self.support or self.target or self.object
        if self.kind == "navigate":
            return self.support or "table"
        return self.target or self.object

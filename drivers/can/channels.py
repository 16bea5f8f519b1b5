"""Per-channel sensor configuration: counts to SI, and the range beyond which a reading is saturated.

- spring: a linear displacement sensor, value = gain * counts + offset (m);
- encoder: a motor encoder on a pulley (the paper's motor-joint case), delta = R theta with
  theta = 2 pi counts / (counts_per_rev * gear_ratio) (m of cable).
A reading outside ``range_m`` is flagged saturated, as force sensors flag readings beyond 105 % of
their calibrated range.

Stuck detection (``stuck_after``) belongs where a live sensor must move: a spring sensor whose noise
spans more than a count changes its reading every few samples, so hundreds of identical counts in a
row mean it stopped measuring. An encoder on a motor at rest, or a spring sensor quieter than its
resolution, repeats its count while working, so by default encoders are never judged stuck.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.can.protocol import MAX_NODE, identifier


class ChannelConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    cable: str = Field(description="the mechanism cable this channel measures")
    kind: Literal["spring", "encoder"] = "spring"
    node: int = Field(ge=1, le=MAX_NODE, description="CAN node: frame 0x680 + node (spring) or 0x6A0 + node (encoder)")
    gain_m_per_count: float = Field(default=1e-7, description="spring: metres per ADC count")
    offset_m: float = 0.0
    counts_per_rev: int = Field(default=4096, gt=0, description="encoder counts per motor revolution")
    gear_ratio: float = Field(default=1.0, gt=0, description="motor turns per pulley turn")
    pulley_radius_mm: float = Field(default=3.4577, gt=0, description="encoder: the pulley's radius, mm")
    range_m: tuple[float, float] = Field(default=(-0.05, 0.05), description="readings outside are saturated")
    stuck_after: int | None = Field(
        default=None,
        ge=0,
        description=(
            "identical counts in a row that make this channel stuck; 0: never; unset: the driver's stuck_after "
            "for a spring, never for an encoder (a motor at rest repeats its count)"
        ),
    )

    @model_validator(mode="after")
    def _range_ordered(self) -> ChannelConfig:
        if not self.range_m[0] < self.range_m[1]:
            raise ValueError(f"range_m must be [low, high] with low < high, got {list(self.range_m)}")
        return self

    @property
    def m_per_count(self) -> float:
        if self.kind == "spring":
            return self.gain_m_per_count
        return 2.0 * math.pi * self.pulley_radius_mm * 1e-3 / (self.counts_per_rev * self.gear_ratio)

    @property
    def offset(self) -> float:
        return self.offset_m if self.kind == "spring" else 0.0

    @property
    def can_id(self) -> int:
        return identifier(self.kind, self.node)

    def stuck_limit(self, default: int) -> int:
        """Identical counts in a row that make this channel stuck (0: never)."""
        if self.stuck_after is not None:
            return self.stuck_after
        return default if self.kind == "spring" else 0


def default_channels(cable_names: tuple[str, ...]) -> list[ChannelConfig]:
    """Spring sensors on nodes 1..n in the mechanism's cable order, 0.1 um per count."""
    return [ChannelConfig(cable=name, node=i + 1) for i, name in enumerate(cable_names)]

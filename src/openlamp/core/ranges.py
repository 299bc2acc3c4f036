"""Bounded numbers for the elements of settings' tuples (a mount, an offset, a span), so a tuple's values
are checked where they are read, as a single setting's ``Field(ge=, le=)`` bounds are."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

OffsetM = Annotated[float, Field(ge=-1000.0, le=1000.0)]
"""A signed offset or position in metres: within a kilometre (a sensor's mount, a prism, a band)."""
AngleDeg = Annotated[float, Field(ge=-360.0, le=360.0)]
"""A signed angle in degrees, within a turn either way."""
Share = Annotated[float, Field(ge=0.0, le=1.0)]
"""A share of something, 0 to 1."""
Ratio = Annotated[float, Field(ge=0.0, le=10.0)]
"""A ratio of two like quantities, 0 to 10 (an overrun of ten times is no longer an overrun)."""
SpanS = Annotated[float, Field(ge=0.0, le=86_400.0)]
"""A span of time in seconds, at most a day."""
SpeedMS = Annotated[float, Field(ge=0.0, le=100.0)]
"""A ground robot's speed in m/s, at most 100."""
GridCount = Annotated[int, Field(ge=1, le=100)]
"""A count of junctions along one side of a simulated grid of tunnels."""

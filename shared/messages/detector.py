"""Requests to the detector (``initialize`` and the scale-out work share)."""

from __future__ import annotations

from pydantic import Field

from .base import Message
from .sensors import PointCloud

__all__ = ["DetectRequest"]


class DetectRequest(Message):
    """Detect templates in a model of the cell.

    Sent by an operator's ``initialize`` (``cloud`` None: the latest fused model, ``templates``
    empty: every template of the library) and by a detector to its peers for their share of a
    request (``cloud`` and ``templates`` set, ``request_id`` naming the whole request).
    """

    schema_name = "detector.DetectRequest/1"

    request_id: str = ""
    templates: list[str] = Field(default_factory=list, description="Names; empty: the whole library")
    cloud: PointCloud | None = None
    voxel_m: float | None = Field(
        default=None, gt=0, description="A share's working voxel, the whole request's (None: the detector's own)"
    )

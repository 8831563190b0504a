"""The object library's replies and events (templates themselves are ``ObjectTemplate``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .base import Message, Struct
from .perception import TemplateGrasps

__all__ = ["GraspsUpdate", "ObjectChange", "ObjectInfo", "ObjectList"]


class ObjectInfo(Struct):
    """What the library knows of one template, without its cloud (for listings)."""

    name: str
    material: str = ""
    colour: str = ""
    notes: str = ""
    version: int = Field(ge=1)
    created_nanos: int = Field(ge=0)
    updated_nanos: int = Field(ge=0)
    point_count: int = Field(ge=0)
    has_mesh: bool = False


class ObjectList(Message):
    """Every template in the library, newest version of each, sorted by name."""

    schema_name = "objectdb.ObjectList/1"

    objects: list[ObjectInfo] = Field(default_factory=list)


class ObjectChange(Message):
    """A template was stored (``put``, with its new version) or removed (``delete``)."""

    schema_name = "objectdb.ObjectChange/1"

    name: str
    change: Literal["put", "delete"]
    version: int = Field(default=0, ge=0, description="The stored version; 0 for a delete")


class GraspsUpdate(Message):
    """Grasps for one stored version of a template (``objectdb/grasps/<name>``, from the planner).

    Grasps are derived from the template's geometry, so storing them keeps the version; a
    version other than the stored one is refused (the template changed meanwhile).
    """

    schema_name = "objectdb.GraspsUpdate/1"

    name: str
    version: int = Field(ge=1)
    grasps: TemplateGrasps

"""Settings shared by every process on the bus, and how services load theirs.

Each service has one settings model (defaults in code) that derives from
:class:`ServiceSettings`. Values come, lowest to highest precedence, from the defaults, an
optional YAML/JSON file (only the keys it has), and ``TELEPICK_<SERVICE>_*`` environment
variables (nested with ``__``, e.g. ``TELEPICK_FUSION_BUS__CONNECT``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from . import keys
from .errors import ConfigError

__all__ = [
    "DEFAULT_ENDPOINT",
    "BusSettings",
    "ServiceSettings",
    "TlsSettings",
    "default_connect",
    "default_tls",
    "load_settings",
    "zenoh_config",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

S = TypeVar("S", bound="ServiceSettings")


def default_connect() -> list[str]:
    """``TELEPICK_CONNECT`` (comma-separated endpoints) or the local router."""
    value = os.environ.get("TELEPICK_CONNECT", "").strip()
    return [e.strip() for e in value.split(",") if e.strip()] or [DEFAULT_ENDPOINT]


class TlsSettings(BaseModel):
    """A client's certificate for the closed bus (mutual TLS, see :mod:`telepick.secure`)."""

    model_config = ConfigDict(extra="forbid")

    ca: Path = Field(description="The bus CA's certificate (PEM)")
    certificate: Path = Field(description="This process's certificate (PEM); its CN is who it is")
    private_key: Path = Field(description="This process's private key (PEM)")


def default_tls() -> TlsSettings | None:
    """From ``TELEPICK_TLS_CA``, ``TELEPICK_TLS_CERT`` and ``TELEPICK_TLS_KEY`` when all are set.

    Like ``TELEPICK_CONNECT``, one set of variables for whatever process runs in a container
    (the service, its health check, a replay), whatever its settings' prefix.
    """
    values = [os.environ.get(f"TELEPICK_TLS_{n}", "").strip() for n in ("CA", "CERT", "KEY")]
    if not any(values):
        return None
    if not all(values):
        raise ConfigError("set all of TELEPICK_TLS_CA, TELEPICK_TLS_CERT and TELEPICK_TLS_KEY, or none")
    return TlsSettings(ca=Path(values[0]), certificate=Path(values[1]), private_key=Path(values[2]))


class BusSettings(BaseModel):
    """How a process joins the Zenoh network."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["client", "peer", "router"] = "client"
    connect: list[str] = Field(default_factory=default_connect, description="Endpoints to connect to")
    listen: list[str] = Field(default_factory=list, description="Endpoints to listen on")
    zenoh_config: Path | None = Field(
        default=None, description="A Zenoh JSON5 config file (else ZENOH_CONFIG, if set)"
    )
    multicast_scouting: bool = Field(default=False, description="Off: peers are found by endpoint")
    connect_timeout_s: float = Field(
        default=10.0, ge=0, description="How long a client waits for its router at start (0: fail at once)"
    )
    cell: str = Field(default="c1", description="The work cell's key chunk")
    shared_memory_mb: int = Field(
        default=32, ge=0,
        description="Zenoh shared memory for this process's large payloads (frames, clouds): receivers on the "
        "same host map them instead of reading a socket; 0: off",
    )
    tls: TlsSettings | None = Field(
        default_factory=default_tls,
        description="Client certificate for a tls/ router (else $TELEPICK_TLS_CA/_CERT/_KEY)",
    )


def zenoh_config(settings: BusSettings) -> Any:
    """A ``zenoh.Config`` from a JSON5 file or ``ZENOH_CONFIG``, overridden by the settings."""
    import zenoh

    path = settings.zenoh_config or os.environ.get("ZENOH_CONFIG")
    try:
        config = zenoh.Config.from_file(str(path)) if path else zenoh.Config()
        config.insert_json5("mode", json.dumps(settings.mode))
        if settings.connect:
            config.insert_json5("connect/endpoints", json.dumps(settings.connect))
            if settings.mode == "client":
                config.insert_json5("connect/timeout_ms", json.dumps(int(settings.connect_timeout_s * 1000)))
        if settings.listen:
            config.insert_json5("listen/endpoints", json.dumps(settings.listen))
        config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
        if settings.tls is not None:
            from .certs import CertPaths
            from .secure import client_tls

            paths = CertPaths(settings.tls.ca, settings.tls.certificate, settings.tls.private_key)
            missing = paths.missing()
            if missing:
                raise ConfigError(f"TLS file(s) not found: {', '.join(map(str, missing))}")
            config.insert_json5("transport/link/tls", json.dumps(client_tls(paths)))
    except ConfigError:
        raise
    except Exception as error:  # zenoh raises ZError for bad files and values
        raise ConfigError(f"invalid Zenoh configuration: {error}") from error
    return config


class _FileSource(PydanticBaseSettingsSource):
    """Values from the optional YAML/JSON file given to :func:`load_settings`."""

    def __init__(self, settings_cls: type[BaseSettings], values: dict[str, Any]):
        super().__init__(settings_cls)
        self._values = values

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return self._values.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self._values)


class ServiceSettings(BaseSettings):
    """Base of every service's settings: the bus, and the service's name."""

    model_config = SettingsConfigDict(extra="forbid", env_nested_delimiter="__")

    service_name: ClassVar[str] = ""
    _file_values: ClassVar[dict[str, Any]] = {}

    bus: BusSettings = Field(default_factory=BusSettings)
    health_period_s: float = Field(default=1.0, gt=0, description="How often Health is published")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("service_name"):
            keys.validate(cls.service_name, "service")
            cls.model_config = SettingsConfigDict(
                extra="forbid",
                env_nested_delimiter="__",
                env_prefix=f"telepick_{cls.service_name}_",
            )

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return init_settings, env_settings, _FileSource(settings_cls, cls._file_values)


def _read_file(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f"cannot read config file {path}: {error.strerror}") from error
    try:
        values = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as error:
        raise ConfigError(f"config file {path} is not valid {path.suffix.lstrip('.') or 'YAML'}: {error}") from error
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path} must hold a mapping of settings")
    return values


def load_settings(model: type[S], path: Path | None = None, **overrides: Any) -> S:
    """Defaults < file < environment < ``overrides`` (e.g. command-line flags)."""
    values = _read_file(path) if path else {}
    try:
        model._file_values = values
        return model(**overrides)
    except ValidationError as error:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in error.errors()
        )
        raise ConfigError(f"invalid {model.service_name or model.__name__} settings: {problems}") from error
    finally:
        model._file_values = {}

"""The base of every service's settings: frozen, read from flags, ``<PREFIX><FIELD>`` env vars, ``.env``, defaults.

Precedence, highest first: a flag (a keyword given to :meth:`Settings.load`; None = not given), the environment
variable, the ``.env`` file in the working directory, the field's default. A subclass sets ``env_prefix``
(``DEXMODE_VLA_``); a value that does not parse is one :class:`~services.common.errors.ValidationError` line
naming its variable.
"""

from __future__ import annotations

from typing import Any, Self

import pydantic
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.common.errors import ValidationError


class Settings(BaseSettings):
    """Frozen settings; an unknown flag is an error, other services' variables in ``.env`` are not.

    ``.env`` is shared: compose reads it for interpolation and every service reads its own prefix from it, so
    keys that are not this model's are ignored (``extra="ignore"``) rather than refused.
    """

    model_config = SettingsConfigDict(frozen=True, extra="ignore", env_file=".env", env_file_encoding="utf-8")

    @classmethod
    def load(cls, **flags: Any) -> Self:
        """Settings from flags (None = not given), env vars, ``.env`` and defaults.

        Raises:
            ValidationError: a flag this model does not have, or a value that does not parse, named by its env
                var (one line).
        """
        unknown = sorted(set(flags) - set(cls.model_fields))
        if unknown:
            raise ValidationError(cls.env_name((unknown[0],)), "not a setting of this service")
        try:
            return cls(**{k: v for k, v in flags.items() if v is not None})
        except pydantic.ValidationError as err:
            first = err.errors()[0]
            raise ValidationError(cls.env_name(first["loc"]), first["msg"]) from None

    @classmethod
    def env_name(cls, loc: tuple[int | str, ...]) -> str:
        """The variable behind an error location: ``("engine", "max_batch")`` → ``DEXMODE_VLA_ENGINE__MAX_BATCH``."""
        names = [str(p) for p in loc if isinstance(p, str)] or ["?"]
        delimiter = cls.model_config.get("env_nested_delimiter")
        name = delimiter.join(names) if delimiter else names[0]  # without nesting, list indices etc. are dropped
        return f"{cls.model_config.get('env_prefix', '')}{name.upper()}"


EmptyIsNone = pydantic.BeforeValidator(lambda value: None if value == "" else value)
"""``Annotated[str | None, EmptyIsNone]``: an empty env var or flag means unset, as ``os.environ.get(...) or None``."""

"""The one error of the dataset export: a one-line reason the CLI prints as is."""

from __future__ import annotations

from services.common.errors import DexmodeError


class ExportError(DexmodeError):
    """The export cannot go on (bad selection, bad output directory, an episode that cannot be exported)."""

"""Configuration: every setting the Python side reads from the environment, in one pydantic-settings class.

Each field is read from ``HAIRLOOK_<FIELD>`` (``HAIRLOOK_HAIRPT``, ``HAIRLOOK_ORDER_LIB`` ...). ``settings()``
builds a fresh instance on every call, so a changed environment (tests, a worker's child process) is seen.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def source_checkout() -> Path | None:
    """The repository root when the package runs from a source checkout (an editable install), else None: an
    installed wheel or a container image has no build/ folder next to the package to look into."""
    root = Path(__file__).resolve().parents[2]
    if (root / "pyproject.toml").is_file() and (root / "renderer_cpp").is_dir():
        return root
    return None


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HAIRLOOK_", extra="ignore")

    hairpt: str | None = Field(
        None, description="the renderer binary; when set, that file or none (no search). Default: "
                          "<checkout>/build/hairpt, then hairpt on PATH")
    order_lib: str | None = Field(
        None, description="libhairlook_order.so (native SAH segment order); when set, that file or none. "
                          "Default: next to hairpt, then <checkout>/build")
    order_threads: int | None = Field(None, ge=1, le=1024,
                                      description="threads of the native segment order (default: 2 where there are 2 cores or more)")
    peer_venv: str | None = Field(
        None, description="virtual environment with Blender's bpy for `hairlook bench peer` "
                          "(default <checkout>/.venv-peer, else ~/.cache/hairlook/venv-peer)")


def settings() -> Settings:
    return Settings()

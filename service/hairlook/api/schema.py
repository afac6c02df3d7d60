"""The OpenAPI document of the service (api/openapi.json is this, checked in; a test fails when it drifts)."""

from __future__ import annotations

import json
from typing import Any

from hairlook.api.app import create_app
from hairlook.config import Settings


def openapi_document() -> dict[str, Any]:
    """Built from the app's routes without opening a store or starting workers."""
    app = create_app(Settings(data_dir="/nonexistent", api_token=""), start_workers=False)
    return app.openapi()


def openapi_text() -> str:
    return json.dumps(openapi_document(), indent=2, sort_keys=True) + "\n"


def main() -> int:
    """python -m hairlook.api.schema [PATH]: print the document, or write it to PATH (api/openapi.json)."""
    import sys

    text = openapi_text()
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w", encoding="utf-8") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The yardstick of `hairlook bench service --only reads`: a bare FastAPI app with one async JSON route, served by
the same uvicorn as `hairlook serve`, so the bench can say what the service's reads cost beyond FastAPI itself."""

from __future__ import annotations

from fastapi import FastAPI

app = FastAPI()


@app.get("/ping")
async def ping() -> dict[str, str]:
    return {"status": "ok"}

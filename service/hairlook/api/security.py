"""Response headers that keep a browser from doing what the service never asks of it.

Every response: ``X-Content-Type-Options: nosniff`` (an output served as image/png is never run as a script or
a page) and ``Referrer-Policy: no-referrer``. HTML pages (the artist page, the job pages, the dashboard, /docs)
also: a Content-Security-Policy that allows only this origin's scripts, styles and images (no inline script, no
CDN, no plugin), no framing (``frame-ancestors 'none'``, and ``X-Frame-Options: DENY`` for older browsers), and
forms and base URLs to this origin only. The pages ship every script they run (hairlook.api.web), so the policy
costs them nothing; a script injected into a page could not run, nor read the token the page keeps.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

CONTENT_SECURITY_POLICY = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
                           "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
                           "frame-ancestors 'none'")
ALWAYS = [(b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer")]
HTML = [(b"content-security-policy", CONTENT_SECURITY_POLICY.encode()), (b"x-frame-options", b"DENY")]


class SecurityHeaders:
    """ASGI middleware adding the headers above (a plain ASGI wrapper: streamed responses pass unbuffered)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                ctype = next((v for k, v in headers if k.lower() == b"content-type"), b"")
                extra = ALWAYS + (HTML if ctype.startswith(b"text/html") else [])
                headers += [(k, v) for k, v in extra if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)

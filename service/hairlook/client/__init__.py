"""A client of the render service's REST API, HTTP only: ``hairlook.client.http.HairlookClient`` and the CLI
commands built on it in commands.py (``hairlook submit``, ``hairlook jobs``, ``hairlook job show|cancel``). Nothing
is imported here, so the CLI loads httpx only when a client command runs."""

"""The REST API (FastAPI): routes per resource, the OpenAPI document in api/openapi.json."""

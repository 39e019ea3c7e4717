"""The HTTP/WebSocket face of crashcast (FastAPI): `api.app.build_app(settings)`."""

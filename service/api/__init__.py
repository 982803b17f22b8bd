"""The HTTP service (FastAPI): ``service.api.app.create_app``. Import nothing heavy here:
planning workers import ``service.api.worker`` through this package."""

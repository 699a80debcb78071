"""The localization service (``semloc serve``): a FastAPI app around one loaded map, and its web page."""

from semloc.service.app import create_app, plan_threads

__all__ = ["create_app", "plan_threads"]

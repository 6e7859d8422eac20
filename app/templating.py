"""The one Jinja2 environment of the app (autoescape on for every template)."""
from __future__ import annotations

from pathlib import Path

from fastapi.templating import Jinja2Templates
from jinja2 import Environment, FileSystemLoader, select_autoescape

from app.security import escaped_id_parts

TEMPLATES_DIR = Path(__file__).resolve().parent / "templates"
STATIC_DIR = Path(__file__).resolve().parent / "static"

templates = Jinja2Templates(env=Environment(
    loader=FileSystemLoader(str(TEMPLATES_DIR)),
    autoescape=select_autoescape(default=True, default_for_string=True),
))
# Worker ids: plain text runs and visible escapes (the console's `worker_id` macro); still autoescaped.
templates.env.filters["id_parts"] = escaped_id_parts

"""Command-line interface. Each module adds its commands to :data:`app`; heavy packages are
imported inside the commands so that ``dynmap --help`` stays fast."""

from dynmap.cli import (  # noqa: F401  (registers commands)
    calibrate,
    convert,
    demo,
    evaluate,
    export,
    mapping,
    predict,
    project,
    simulate,
    train,
)
from dynmap.cli.app import app

__all__ = ["app"]

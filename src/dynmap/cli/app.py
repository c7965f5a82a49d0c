"""The typer application; command modules register themselves on it."""

from __future__ import annotations

import logging

import typer
from typer.core import TyperCommand, TyperGroup

from dynmap import __version__


def _flags_without_value(params: list) -> list:
    # typer's rich help shows a "<bool>" value column for flags, which take no value
    for param in params:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""
    return params


class _Command(TyperCommand):
    def get_params(self, ctx):
        return _flags_without_value(super().get_params(ctx))


class _Group(TyperGroup):
    def get_params(self, ctx):
        return _flags_without_value(super().get_params(ctx))


class _App(typer.Typer):
    """Every command of the app uses :class:`_Command`."""

    def command(self, *args, **kwargs):
        kwargs.setdefault("cls", _Command)
        return super().command(*args, **kwargs)


app = _App(
    cls=_Group,
    name="dynmap",
    help="Static 3D maps from LiDAR scans with learned dynamic-object probabilities "
         "(Ruchti & Burgard). Run `dynmap demo` for the whole pipeline on built-in data.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
    rich_markup_mode="markdown",  # docstrings wrap as paragraphs
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"dynmap {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """dynmap command-line interface."""
    show_logging()


class _EchoHandler(logging.Handler):
    """Log records as lines on the terminal (resolved at each record, so a captured or
    redirected stdout gets them)."""

    def emit(self, record: logging.LogRecord) -> None:
        typer.echo(self.format(record))


def show_logging(level: int = logging.INFO) -> None:
    """Print the library's log messages (``dynmap.*`` loggers) from ``level`` on."""
    logger = logging.getLogger("dynmap")
    if not any(isinstance(h, _EchoHandler) for h in logger.handlers):
        logger.addHandler(_EchoHandler())
    logger.setLevel(level)


def fail(message: str) -> None:
    """Print an error for the user (no traceback) and exit with status 1."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(1)

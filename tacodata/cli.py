"""The ``tacodata`` command line: a thin Typer layer over the stage functions.

Each command module in ``tacodata.commands`` registers its commands on the one app; they parse
arguments, call the same function a notebook would, and print. User errors (TacoError) become
one ``error: ...`` line on stderr and exit status 2 (CONTRACT §5).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import typer

from tacodata.errors import TacoError

app = typer.Typer(
    name="tacodata",
    help="Curate LeRobot datasets for tactile policy post-training (the data side of TACO).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)

# Every module in tacodata.commands registers its commands; these come first in --help.
_FIRST = ["demo", "inspect", "edit", "sim", "ingest", "stages", "imagine", "filter", "view", "export", "push", "run",
          "policy", "serve"]


def _command_modules() -> list[str]:
    import tacodata.commands

    found = sorted(m.name for m in pkgutil.iter_modules(tacodata.commands.__path__) if not m.name.startswith("_"))
    return [m for m in _FIRST if m in found] + [m for m in found if m not in _FIRST]


for _name in _command_modules():
    importlib.import_module(f"tacodata.commands.{_name}").register(app)


def main() -> None:
    """Console entry point: run the app, turning user errors into ``error:`` lines."""
    try:
        app(standalone_mode=False)
    except TacoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        print("error: aborted", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        print("error: interrupted; no output was written", file=sys.stderr)
        sys.exit(130)
    except typer.TyperException as exc:  # usage errors: a missing argument, a bad option value
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        ctx = getattr(exc, "ctx", None)
        hint = f" (see: {ctx.command_path} --help)" if ctx is not None else ""
        print(f"error: {message}{hint}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()

"""``ddbench`` command-line interface (typer).

Conventions: every command that reports figures takes ``--json`` and then prints exactly one JSON
object on stdout (logs and progress go to stderr). Bad input prints one line naming the
file/field/value and what was expected, and exits with code 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import json
import sys
from typing import Any, Optional

import typer
from rich.console import Console

from ddbench.errors import UserError

app = typer.Typer(name="ddbench", help="Benchmark learned quadrotor residual models and adaptive controllers.",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
err_console = Console(stderr=True)
_STATE: dict[str, Any] = {"debug": False}


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors.")) -> None:
    _STATE["debug"] = debug


def emit(obj: dict[str, Any], as_json: bool, human: Optional[str] = None) -> None:
    """Print one JSON object on stdout (``--json``) or the human-readable text."""
    if as_json:
        sys.stdout.write(json.dumps(obj, default=_default, sort_keys=True) + "\n")
    else:
        Console().print(human if human is not None else json.dumps(obj, indent=2, default=_default))


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ---------------------------------------------------------------------------------------------
@app.command("list")
def list_cmd(kind: str = typer.Argument("all", help="models | controllers | trajectories | winds | vehicles | scenarios | all"),
             as_json: bool = typer.Option(False, "--json")) -> None:
    """List registered components."""
    from ddbench import catalog

    out = catalog.listing(kind)
    human = "\n".join(f"[bold]{k}[/bold]: {', '.join(v)}" for k, v in out.items())
    emit(out, as_json, human)


def main(argv: Optional[list[str]] = None) -> None:
    """Console-script entry: map UserError to one line + exit 2 (traceback with --debug)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        app(args=argv, standalone_mode=False)
    except UserError as err:
        if debug:
            raise
        err_console.print(f"error: {err}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(err.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err_console.print("aborted")
        sys.exit(130)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except Exception as err:  # click usage errors
        import click

        if isinstance(err, click.exceptions.ClickException):
            err.show()
            sys.exit(2)
        if isinstance(err, click.exceptions.Exit):
            sys.exit(err.exit_code)
        raise


if __name__ == "__main__":
    main()

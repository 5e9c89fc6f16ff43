"""The ``pagtm`` command line: parsing and printing over the library, one module per group of
commands (``recall``: eval, table, ablate; ``deploy``: bench, export, kernel; ``maps``: download,
index, localize; ``tune``; ``figures``: plot, show; ``manage``: methods, cache).

Every argument is checked before any model runs: a bad value ends with one line naming it and
the fix, and exit code 1 or 2, never a traceback (``pagtm --debug ...`` shows one).
"""

from __future__ import annotations

import os
import traceback
import warnings

import click

from ..errors import InputError


# -- errors ----------------------------------------------------------------------------------------
_EXPECTED = (ValueError, TypeError, LookupError, OSError, RuntimeError)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    if isinstance(exc, _EXPECTED) and type(exc).__module__.startswith(("pagtm", "builtins")):
        return text
    return f"{type(exc).__name__}: {text} (run `pagtm --debug ...` for the traceback)"


class _BadInput(click.ClickException):
    """A value the user set (an option, an environment variable) that cannot work: exit code 2."""

    exit_code = 2


class _Main(click.Group):
    """Turns any error into one line and exit code 1 (``--debug`` re-raises), and prints warnings
    as ``warning: ...`` lines."""

    def invoke(self, ctx: click.Context):
        debug = bool(ctx.params.get("debug")) or os.environ.get("PAGTM_DEBUG") == "1"
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = lambda message, category, *a, **k: click.echo(f"warning: {message}", err=True)
            try:
                return super().invoke(ctx)
            except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
                raise
            except KeyboardInterrupt:
                raise click.Abort() from None
            except InputError as exc:
                if debug:
                    traceback.print_exc()
                raise _BadInput(str(exc)) from None
            except Exception as exc:
                if debug:
                    traceback.print_exc()
                raise click.ClickException(_one_line(exc)) from None


@click.group(cls=_Main)
@click.option("--debug", is_flag=True, help="show the full traceback of an error")
@click.version_option(package_name="pagtm")
def main(debug: bool) -> None:
    """pagtm: training-free token reduction (PAGTM, ToMe, ToFu, PiToMe, Top-K) for DINOv2 place recognition."""


from . import deploy, figures, manage, maps, recall, tune  # noqa: E402  (each registers its commands)

for _module in (recall, deploy, figures, maps, tune, manage):
    for _command in _module.COMMANDS:
        main.add_command(_command)

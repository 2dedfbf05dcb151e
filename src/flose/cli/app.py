"""The ``flose`` command (the Typer app, shared option checks and the entry point): thin wrappers that parse arguments, call the library, print and write.

Exit codes: 0 done; 1 a check found problems; 2 a user mistake (one line: file, problem, fix; no traceback);
3 ``--input``: the pose is low-confidence; 4 ``--input``: no pose; 5 a dataset run finished with skipped or failed
items (listed in ``FILE.csv.skipped.jsonl``); 130 interrupted (rerun the same command to resume).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

import typer

from flose.errors import FloseInputError
from flose.inference.config import InferenceConfig
from flose.io.files import check_writable

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="Flose: 6D object pose estimation by conditional flow matching, with BOP tools.")
QUIET = {"on": False}
EXIT_LOW_CONFIDENCE, EXIT_FAILED, EXIT_SKIPS = 3, 4, 5
#: --appearance of predict / export: the checkpoint's backend with its weights somewhere else.
APPEARANCE_HELP = ("the checkpoint's appearance backend at another location, e.g. dinov2:/path/to/dinov2-giant (same "
                   "backend; get the paper's weights once with: huggingface-cli download facebook/dinov2-giant "
                   "--local-dir /path/to/dinov2-giant)")


def console():
    from rich.console import Console  # only for printing

    # under torchrun only rank 0 prints; piped output is not wrapped
    quiet = QUIET["on"] or int(os.environ.get("RANK", "0")) != 0
    return Console(quiet=quiet, soft_wrap=not sys.stdout.isatty())


def _version(value: bool):
    if value:
        from importlib.metadata import version

        print(f"flose {version('flose')}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="print the version and exit"),
          quiet: bool = typer.Option(False, "--quiet", "-q", help="print only errors")):
    QUIET["on"] = quiet


def at_least(name: str, value, lo) -> None:
    """A numeric flag's lower bound (one-line error naming the flag)."""
    if value is not None and value < lo:
        raise FloseInputError(None, f"{name} {value} is below {lo}", f"pass {name} {lo} or more", field=name)


def check_device(device: str | None) -> None:
    """--device: cpu, cuda or cuda:N, and CUDA only when torch sees a GPU (checked before any work)."""
    if device is None:
        return
    import torch  # only to see the devices

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise FloseInputError(None, f"unknown device {device!r}", "use cpu, cuda or cuda:N", field="--device") from None
    if dev.type not in ("cpu", "cuda"):
        raise FloseInputError(None, f"device {device!r} is not supported", "use cpu, cuda or cuda:N", field="--device")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FloseInputError(None, f"--device {device}: torch sees no CUDA GPU",
                              "use --device cpu, or install the CUDA build of torch (see the README)", field="--device")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise FloseInputError(None, f"--device {device}: only {torch.cuda.device_count()} CUDA devices",
                              "use cuda:0 .. cuda:N-1", field="--device")


def check_out_folder(out: Path, what: str) -> None:
    """An output folder: not a file, not under a file, writable (before any work)."""
    if out.exists() and not out.is_dir():
        raise FloseInputError(out, f"{what} is a file", "pass a folder", field="--out")
    check_writable(out / ".flose-write-test", what)


def check_checkpoint(checkpoint: Optional[Path]) -> None:
    if checkpoint is not None and not checkpoint.is_dir():
        raise FloseInputError(checkpoint, "checkpoint folder not found", "pass the --out folder of `flose train` or "
                              "`flose export`, or leave --checkpoint out for the packaged model", field="--checkpoint")


def inference_config(preset: str, **overrides) -> InferenceConfig:
    """The preset with the flags the user gave (None = not given) replaced; validated."""
    return InferenceConfig.preset(preset, **{k: v for k, v in overrides.items() if v is not None})




def main(argv: list[str] | None = None) -> int:
    try:
        rc = app(args=argv, standalone_mode=False)
        if isinstance(rc, int):
            return rc
    except FloseInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except typer.Exit as exc:
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as exc:  # click usage errors, and user-input errors from libraries
        usage, abort = _click_exception_types()
        if isinstance(exc, usage):
            exc.show()
            return exc.exit_code
        if isinstance(exc, abort):
            print("interrupted: rerun the same command to resume", file=sys.stderr)
            return 130
        if os.environ.get("FLOSE_DEBUG"):
            raise
        if isinstance(exc, OSError) and exc.filename:
            print(f"error: {exc.filename}: {exc.strerror or exc} (fix: check the path and its permissions)", file=sys.stderr)
            return 2
        if isinstance(exc, (OSError, ValueError)):  # from a library, on input no check above caught
            msg = " ".join(str(exc).split()) or type(exc).__name__
            print(f"error: {msg} (fix: check the input files and flags; FLOSE_DEBUG=1 shows the traceback)", file=sys.stderr)
            return 2
        raise
    return 0


def _click_exception_types() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """Usage-error and abort classes of click and of the copy of click that typer >= 0.24 carries
    (``typer._click``: its exceptions are not click's, so both are caught)."""
    import click.exceptions as ce

    usage, abort = [ce.ClickException], [ce.Abort]
    try:
        import typer._click.exceptions as te

        usage.append(te.ClickException)
    except ImportError:  # older typer: click itself
        pass
    if hasattr(typer, "Abort"):
        abort.append(typer.Abort)
    return tuple(usage), tuple(abort)



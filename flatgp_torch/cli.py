"""Command-line entry points ``train.py`` / ``flatgp-train`` and ``evaluate.py`` / ``flatgp-evaluate``.

Every run has two phases. *Preparation* reads and checks all input -- the config and its
overrides, the system and its parameters, the posterior file -- and claims the run directory.
Any problem there is the user's input: one line on stderr, exit code 2, no traceback, and
nothing is written (the run directory is claimed last). *Execution* then runs the pipeline;
its result files are written atomically, so an interrupt (SIGINT, Ctrl-C, or SIGTERM) leaves
complete files or none, marks the run ``interrupted`` and exits with 130 (143 for SIGTERM).
Any other exception (``MemoryError`` included) marks the run ``failed``, writes its traceback
to :data:`~flatgp_torch.rundir.ERROR_FILE` in the run directory and is reported in one line
with exit code 1; ``--debug`` shows the traceback instead. A closed stdout (``train.py ... |
head -1``) never changes the outcome: further output is dropped.

Exit codes: 0 success, 1 internal error, 2 bad input, 130 interrupted, 143 terminated.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn, TextIO

from flatgp_torch import config as config_module
from flatgp_torch.execution.allocator import retain_freed_memory
from flatgp_torch.rundir import ERROR_FILE, RunDirectory, RunKind

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_TERMINATED",
    "evaluate_main",
    "train_main",
]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 128 + signal.SIGTERM


class _Terminated(KeyboardInterrupt):
    """SIGTERM, delivered to the main thread like Ctrl-C."""


def _raise_terminated(signum: int, frame: FrameType | None) -> NoReturn:
    raise _Terminated


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into :class:`_Terminated` while the block runs (main thread only)."""
    try:
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _PipeSafeStream:
    """A text stream that stops writing, silently, once its reader has gone (EPIPE)."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self.closed_by_reader = False

    def write(self, text: str) -> int:
        if not self.closed_by_reader:
            self._guard(lambda: self._stream.write(text))
        return len(text)

    def flush(self) -> None:
        if not self.closed_by_reader:
            self._guard(self._stream.flush)

    def _guard(self, action: Callable[[], object]) -> None:
        try:
            action()
        except BrokenPipeError:
            self.closed_by_reader = True
            # Point the descriptor at /dev/null so that the interpreter's final flush is quiet.
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), self._stream.fileno())

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


@contextmanager
def _pipe_safe_stdout() -> Iterator[None]:
    original = sys.stdout
    sys.stdout = _PipeSafeStream(original)  # type: ignore[assignment]
    try:
        yield
    finally:
        sys.stdout = original


class _UsageError(Exception):
    """Raised by :class:`_Parser` instead of printing usage and exiting."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (the caller prints and exits 2)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(message)


def _common_parser(prog: str, description: str) -> _Parser:
    parser = _Parser(prog=prog, description=description)
    parser.add_argument("config", type=Path, help="YAML experiment config (see configs/)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set gp.iterations=50 (value parsed as YAML)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="run directory (default: a fresh timestamped one)"
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace --out if it holds an earlier run"
    )
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an internal error"
    )
    return parser


def _fail(prog: str, message: object) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _execute(prog: str, run: RunDirectory, body: Callable[[], object], debug: bool) -> int:
    """Run ``body`` in the claimed run directory (keeping freed memory in this process, as the
    workers do: :func:`~flatgp_torch.execution.allocator.retain_freed_memory`) and record how it
    ended."""
    retain_freed_memory()
    try:
        with _pipe_safe_stdout():
            body()
    except KeyboardInterrupt as interrupt:
        terminated = isinstance(interrupt, _Terminated)
        run.finish("interrupted", signal="SIGTERM" if terminated else "SIGINT")
        print(f"{prog}: interrupted; partial run left in {run.path}", file=sys.stderr)
        return _interrupt_exit_code(interrupt)
    except BaseException as error:
        summary = _one_line(error)
        run.write_text(ERROR_FILE, traceback.format_exc())
        run.finish("failed", error=summary)
        if debug or not isinstance(error, Exception):
            raise
        print(
            f"{prog}: error: internal error: {summary}"
            f" (traceback in {run.path / ERROR_FILE}; --debug shows it)",
            file=sys.stderr,
        )
        return EXIT_FAILED
    run.finish("complete")
    return EXIT_OK


def _interrupt_exit_code(interrupt: KeyboardInterrupt) -> int:
    return EXIT_TERMINATED if isinstance(interrupt, _Terminated) else EXIT_INTERRUPTED


def _one_line(error: BaseException) -> str:
    message = str(error).strip().splitlines()
    return f"{type(error).__name__}: {message[0]}" if message else type(error).__name__


def _run_directory(
    args: argparse.Namespace,
    config: config_module.ExperimentConfig,
    kind: RunKind,
    command: Sequence[str],
    extra: dict[str, object],
    inputs: Sequence[Path],
) -> RunDirectory:
    """Claim the run directory; ``inputs`` (the files the run reads) must survive an overwrite."""
    return RunDirectory.create(
        kind=kind,
        config_name=config.output.name,
        runs_root=config.output.runs_root,
        out=args.out,
        overwrite=args.overwrite,
        inputs=inputs,
        command=command,
        config_yaml=config_module.dump_yaml(config),
        extra={"config_hash": config_module.config_hash(config), **extra},
    )


def _prepare_then_execute(
    prog: str,
    argv: Sequence[str],
    prepare: Callable[[], tuple[RunDirectory, Callable[[], object]]],
) -> int:
    """Run ``prepare`` (bad input: one line, exit 2), then execute the body it returns.

    ``prepare`` reads and checks the input, claims the run directory last and returns it with
    the pipeline call to run inside it. An unexpected exception while preparing has no run
    directory to record it in: one line, exit 1 (the traceback with ``--debug``).
    """
    with _sigterm_as_interrupt():  # one handler from the first check to the last file
        return _prepare_then_execute_handled(prog, "--debug" in argv, prepare)


def _prepare_then_execute_handled(
    prog: str, debug: bool, prepare: Callable[[], tuple[RunDirectory, Callable[[], object]]]
) -> int:
    try:
        run, body = prepare()
    except (_UsageError, ValueError, OSError) as error:
        return _fail(prog, error)
    except KeyboardInterrupt as interrupt:
        print(f"{prog}: interrupted before the run started; nothing written", file=sys.stderr)
        return _interrupt_exit_code(interrupt)
    except Exception as error:
        if debug:
            raise
        print(
            f"{prog}: error: internal error: {_one_line(error)} (--debug shows the traceback)",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return _execute(prog, run, body, debug)


def _warn_ignored_overrides(prog: str, stage: str, overrides: Sequence[str]) -> None:
    """One warning line per ``--set`` override whose section ``stage`` never reads."""
    for text in config_module.ignored_overrides(stage, overrides):
        print(f"{prog}: warning: --set {text}: not read by {stage}", file=sys.stderr)


def _sweeps(texts: Sequence[str]) -> list[str]:
    """``--sweep KEY=[...]`` options as the one override ``evaluation.sweeps={KEY: [...], ...}``
    (checked by :func:`flatgp_torch.pipelines.sweeps.parse_sweep`: a bad one is a ConfigError)."""
    if not texts:
        return []
    from flatgp_torch.pipelines.sweeps import parse_sweep

    sweeps = dict(parse_sweep(text) for text in texts)
    if len(sweeps) != len(texts):
        raise config_module.ConfigError("--sweep", "a key is swept twice")
    mapping = {key: list(values) for key, values in sweeps.items()}
    return [f"evaluation.sweeps={json.dumps(mapping)}"]


def _invocation(argv: Sequence[str] | None, script: str) -> tuple[str, list[str]]:
    """Program name and arguments: from ``sys.argv`` when ``argv`` is ``None``."""
    if argv is None:
        return Path(sys.argv[0]).name, sys.argv[1:]
    return script, list(argv)


def train_main(argv: Sequence[str] | None = None) -> int:
    """``train.py CONFIG [--set KEY=VALUE ...] [--out DIR] [--overwrite]``."""
    prog, argv = _invocation(argv, "train.py")

    def prepare() -> tuple[RunDirectory, Callable[[], object]]:
        parser = _common_parser(prog, "Collect training data, fit the GP, export its posterior.")
        args = parser.parse_args(argv)
        config = config_module.load_config(args.config, args.overrides)
        from flatgp_torch.pipelines import train as train_pipeline

        setup = train_pipeline.prepare_training(config)
        _warn_ignored_overrides(prog, "train", args.overrides)
        run = _run_directory(args, config, "train", [prog, *argv], {}, [args.config])
        return run, lambda: train_pipeline.run_training(setup, run)

    return _prepare_then_execute(prog, argv, prepare)


def evaluate_main(argv: Sequence[str] | None = None) -> int:
    """``evaluate.py CONFIG [--posterior PATH] [--set KEY=VALUE ...] [--sweep KEY=[V, ...] ...]
    [--out DIR] [--overwrite]``."""
    prog, argv = _invocation(argv, "evaluate.py")

    def prepare() -> tuple[RunDirectory, Callable[[], object]]:
        parser = _common_parser(prog, "Evaluate every configured controller on the true plant.")
        parser.add_argument(
            "--posterior",
            type=Path,
            default=None,
            help="posterior.safetensors (default: the latest training run of this config)",
        )
        parser.add_argument(
            "--sweep",
            action="append",
            default=[],
            dest="sweeps",
            metavar="KEY=[V1,V2,...]",
            help="evaluate at each of these values of KEY (repeatable: the cartesian product;"
            " replaces the config's evaluation.sweeps)",
        )
        args = parser.parse_args(argv)
        config = config_module.load_config(args.config, [*args.overrides, *_sweeps(args.sweeps)])
        from flatgp_torch.pipelines import evaluate as evaluate_pipeline

        setup = evaluate_pipeline.prepare_evaluation(config, args.posterior)
        for note in setup.notes:
            print(f"{prog}: {note}", file=sys.stderr)
        _warn_ignored_overrides(prog, "evaluate", args.overrides)
        run = _run_directory(
            args,
            config,
            "evaluate",
            [prog, *argv],
            {"posterior": str(setup.posterior_path)},
            [args.config, *setup.input_files],
        )
        return run, lambda: evaluate_pipeline.run_evaluation(setup, run)

    return _prepare_then_execute(prog, argv, prepare)

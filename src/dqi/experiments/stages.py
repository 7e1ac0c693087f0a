"""One runner of named stages for `dqi demo`, `dqi assess` and `dqi ablate`.

A stage is skipped when its done check holds (its marker, written last by the work itself: a killed
run picks up where it was, and the library's own journals resume inside a stage). A stage that is a
`dqi` command is given as the command's options (argparse dests -> values, `dqi.cli.command_line`):
the same mapping makes the line written to OUT/commands.txt and the call that does the work, so each
line replays its stage by hand. Each stage's wall time is kept (`Stages.timings`); `merged_timings`
joins them to those of earlier invocations of the same run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from dqi.errors import DQIError

__all__ = ["Stages", "merged_timings", "train_options"]


class Stages:
    """Runs named stages, each skipped when its `done()` holds; logs the command lines, prints progress.

    Args:
        out: the run folder; OUT/commands.txt gets one line per command stage that runs.
        prefix: the progress lines' tag (`[demo] synth: ...`).
        rerun: what the user runs again to go on, for the error messages ("the demo", "dqi assess").
    """

    def __init__(self, out: str | Path, prefix: str, rerun: str) -> None:
        self.out = Path(out)
        self.prefix, self.rerun = prefix, rerun
        self.log = self.out / "commands.txt"
        self.timings: list[tuple[str, float, str]] = []  # (stage, seconds, "ran" or "done before")
        self.out.mkdir(parents=True, exist_ok=True)

    @property
    def ran(self) -> list[tuple[str, float]]:
        """(stage, seconds) of the stages this invocation ran."""
        return [(name, seconds) for name, seconds, status in self.timings if status == "ran"]

    def run(self, name: str, done: Callable[[], bool], call: Callable, *, command: str | None = None,
            options: dict | None = None, always: bool = False) -> None:
        """Run stage `name` unless `done()` holds (or with `always`); then `done()` must hold.

        With `command`, `options` are `dqi COMMAND`'s (dest -> value): the line they parse from is appended
        to OUT/commands.txt, and `call(options)` gets them as that line gives them (paths as strings).
        Without, `call()`. A `DQIError` of the call, or a done check still false after it, is a `DQIError`
        naming the stage (and its line): the finished stages are kept.
        """
        line = ""
        if command is not None:
            from dqi.cli import command_line

            # paths as the strings a shell line gives, so the call sees what `dqi COMMAND` would parse
            options = {key: [str(v) for v in value] if isinstance(value, list) else
                       str(value) if isinstance(value, Path) else value for key, value in (options or {}).items()}
            line = command_line(command, options)
        if not always and done():
            self.timings.append((name, 0.0, "done before"))
            print(f"[{self.prefix}] {name}: done before, skipped", flush=True)
            return
        print(f"[{self.prefix}] {name}: {line}" if line else f"[{self.prefix}] {name} ...", flush=True)
        if line:
            from dqi._util.files import write_atomic

            before = self.log.read_text(encoding="utf-8") if self.log.is_file() else ""
            write_atomic(self.log, before + line + "\n")  # rewritten whole: a kill never leaves half a line
        where = f"\n  {line}" if line else ""
        start = time.perf_counter()
        try:
            call(options) if command is not None else call()
        except DQIError as error:
            raise DQIError(f"step {name!r} failed: {error}{where}\nFinished steps are kept; fix the cause and "
                           f"run {self.rerun} again to go on.") from error
        seconds = time.perf_counter() - start
        if not done():
            raise DQIError(f"step {name!r} did not finish its output{f': {line}' if line else ''}\nFinished steps "
                           f"are kept; fix the cause and run {self.rerun} again to go on.")
        self.timings.append((name, seconds, "ran"))
        print(f"[{self.prefix}] {name}: {seconds:.1f} s", flush=True)


def merged_timings(path: Path, timings: list[tuple[str, float]], total: float):
    """OUT/timings.csv after this invocation: the stages of earlier ones it did not run again, then its own,
    then its total ("total this session"); a killed and resumed run keeps every stage's seconds."""
    import pandas as pd

    new = pd.DataFrame([*timings, ("total this session", total)], columns=["stage", "seconds"])
    if not path.is_file():
        return new
    old = pd.read_csv(path)
    old = old[~old["stage"].isin(set(new["stage"]) | {"total this session"})]
    return pd.concat([old, new], ignore_index=True)


def train_options(config, extra: Path) -> dict:
    """`dqi train`'s options (dest -> value) for a TrainConfig, for `Stages.run(command="train")`.

    A value that no flag of `dqi train` writes (`overrides`, a switch that only turns a setting off, ...)
    goes to the YAML file `extra`, written here and named by `--config`; the line then replays `config`
    exactly (`dqi train` always resumes: `resume` is left out).
    """
    import argparse
    import dataclasses

    import yaml

    from dqi._util.files import write_atomic
    from dqi.cli import command_parser
    from dqi.training.config import TrainConfig

    flags: dict[str, list] = {}
    for action in command_parser("train")._actions:
        if action.option_strings and action.help is not argparse.SUPPRESS:
            flags.setdefault(action.dest, []).append(action)
    defaults = TrainConfig(recipe=config.recipe)  # the recipe's values need no flag beside --recipe
    options, rest = {"labels": config.labels}, {}
    for item in dataclasses.fields(TrainConfig):
        value = getattr(config, item.name)
        default = TrainConfig().recipe if item.name == "recipe" else getattr(defaults, item.name)
        if item.name in ("labels", "out", "resume") or value == default:
            continue
        actions = flags.get(item.name, [])
        # one plain flag, or a lone switch that stores True: what `dqi.cli.command_line` writes as it is
        plain = len(actions) == 1 and (actions[0].nargs != 0 or (value is True and actions[0].const is True))
        (options if plain else rest)[item.name] = value
    if rest:
        write_atomic(extra, yaml.safe_dump(rest, sort_keys=False))
        options["config_file"] = extra
    return options | {"out": config.out}

"""Experiments: the stage runner and run-folder layout that `dqi demo`, `dqi assess` and `dqi ablate` share.

- `stages`: one runner of named stages, each skipped when its done check holds, timed, and logged as the
  `dqi` command line that replays it (OUT/commands.txt); `steps`: the work of a command from its options.
- `layout`: `RunLayout`, every file name of a `dqi assess` run folder, spelled once.
- `ablate`: `dqi ablate`, the paper's Tables 4 and 5 as training runs of one recipe.
- `assess` (with `settings`, `predictors`, `scoring`, `keep`): the self-assessment benchmark
  (docs/self_assessment.md); `ceiling`, `failure_kinds`, `flip`, `paired`: the studies over its folder.
- `command`: `dqi assess`.

Nothing here but `ablate` (built on `dqi.training.train`) imports torch at import time; the heavy imports sit
inside the functions that need them.
"""

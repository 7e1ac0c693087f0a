"""Training and evaluating the online predictors on DQI labels: `dqi train`, `dqi eval`.

`config` (TrainConfig), `recipe` (learning rate, LDS weights, target scale), `trainer` (the loop and its
session), `train` (the command), `distributed` (torchrun/DDP), `data` (the one torch Dataset, split.csv),
`evaluate`. `dqi ablate`, a set of training runs with its own stages, is `dqi.experiments.ablate`.
"""

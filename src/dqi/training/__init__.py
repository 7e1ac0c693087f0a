"""Training and evaluating the online predictors on DQI labels: `dqi train`, `dqi eval`, `dqi ablate`.

`config` (TrainConfig), `train` (the command), `trainer` (the loop), `distributed` (torchrun/DDP),
`data` (the one torch Dataset), `evaluate`, `ablate`.
"""

# The paper's D only: MPC rollouts from the grid of dataset, nothing added.
_target_: pimpcs.aggregate.DataSettings
scenarios: [nominal]
expert_starts: 0
dart_std: [0.0, 0.0]
rounds: 0
starts_per_round: 100
stride: 1
max_queries: null
round_epochs: 50
learner: null
seed: 0
filter: none

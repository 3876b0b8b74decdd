# The paper's D only: MPC rollouts from the start states (conf/start_states), nothing added.
_target_: pimpcs.learn.aggregate.DataSettings
scenarios: [nominal]
expert_starts: 0
dart_std: []        # std of the executed-action noise on u_c: one value (every input) or one per input
rounds: 0
starts_per_round: 100
stride: 1
max_queries: null
round_epochs: 50
learner: null
seed: 0
filter: none
trajectories: null  # keep this many of D's trajectories (seeded by subset_seed; P fitted on them); null: all
subset_seed: 0

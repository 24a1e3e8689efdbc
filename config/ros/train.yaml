# Parameters of online training against fql_sim (lockstep), in rcl's layout.
/**/fql_sim:
  ros__parameters:
    mode: lockstep
    seed: 0
/**/fql_agent:
  ros__parameters:
    mode: train
    algo: fql
    seed: 0
    checkpoint_every: 5000

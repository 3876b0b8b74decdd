# @package _global_
# The robust recipe with held-out perturbation families: leave-one-family-out.
# +experiment=robust draws its DAgger / domain-randomisation rollouts from 8 of the 10 test
# scenarios' own definitions (conf/data/dagger.yaml), so on those the suite is an in-distribution
# test. Here each job trains without one family (its scenarios left out of data.scenarios) and
# the test suite is unchanged: the left-out family's scenarios are held out, the rest as before.
# Families (pimpcs.analysis.distribution.FAMILIES): wind (wind; gust is never trained on, its
# family's), mass (mismatch), rotor (rotor_fault), noise, lag, low_fast, ood; delay is never in
# the recipe's scenarios, so it is held out in every job (and in +experiment=robust).
# Every run carries the tag `trained_on`; the report marks each scenario in-distribution, same
# family or held-out, one section per training set:
#   python -m pimpcs +experiment=robust_lofo -m                         (7 x 5 = 35 DAgger runs)
#   python -m pimpcs +experiment=robust_lofo -m seed=0                  (one seed per family)
#   python -m pimpcs.report --experiment robust-lofo --by trained_on
defaults:
  - robust
  - _self_

hydra:
  sweeper:
    params:
      data.scenarios: >-
        [nominal,mismatch,noise,rotor_fault,lag,low_fast,ood],
        [nominal,wind,noise,rotor_fault,lag,low_fast,ood],
        [nominal,wind,mismatch,noise,lag,low_fast,ood],
        [nominal,wind,mismatch,rotor_fault,lag,low_fast,ood],
        [nominal,wind,mismatch,noise,rotor_fault,low_fast,ood],
        [nominal,wind,mismatch,noise,rotor_fault,lag,ood],
        [nominal,wind,mismatch,noise,rotor_fault,lag,low_fast]
      seed: 0,1,2,3,4
  sweep:
    dir: multirun/robust_lofo/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-seed${seed}

tracking:
  experiment: robust-lofo
  tags:
    recipe: robust_lofo

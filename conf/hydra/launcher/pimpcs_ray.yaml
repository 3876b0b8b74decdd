# Jobs as Ray tasks on a cluster (pimpcs/plugins/ray_launcher.py); docs/experiments.md "Many machines".
#   ray start --head --num-cpus=2      # on the head; `ray start --address=HEAD:6379` on workers
#   python -m pimpcs +experiment=ablation -m hydra/launcher=pimpcs_ray [hydra.launcher.address=HEAD:6379]
_target_: pimpcs.plugins.ray_launcher.RayLauncher
address: auto      # auto: this machine's cluster or $RAY_ADDRESS; host:port; null: a local one
num_cpus: 1        # CPUs each job reserves (a job trains with train.threads torch threads)
remote: {}         # more ray.remote options, e.g. {max_calls: 1} for a fresh process per job
init: {}           # more ray.init keywords, e.g. {runtime_env: {env_vars: {PIMPCS_PROGRESS: "0"}}}

# pirl's preset for a typical SLURM cluster (needs `pip install 'pirl-cli[slurm]'`):
#   pirl train -m hydra/launcher=slurm seed=0,1,2,3 tau_D=1.0,2.0 hydra.launcher.partition=cpu
# One sbatch array for the sweep, one task per run, each run in its own Hydra run directory
# (hydra.sweep.dir, on the shared filesystem) as with every other launcher; submitit's job
# files and logs go to ${hydra.sweep.dir}/.submitit/. Any key of the submitit_slurm launcher can
# be set on the command line as hydra.launcher.KEY=VALUE (`pirl train --cfg hydra
# hydra/launcher=slurm` lists them); cluster-specific sbatch options go in
# hydra.launcher.additional_parameters, e.g. '+hydra.launcher.additional_parameters={mail-type: END}'.
defaults:
  - submitit_slurm

partition: null         # null = the cluster's default partition; e.g. hydra.launcher.partition=cpu
account: null           # e.g. hydra.launcher.account=myproject
qos: null
# cores per run = pirl's `threads` (1 by default, the fastest for these networks; threads=2 asks
# for 2). montecarlo/solve leave threads null: 1 core unless threads=N is given.
cpus_per_task: ${oc.select:threads,1}
mem_gb: 4               # per run; an 8-seed ensemble (num_seeds=8) needs well under 1 GB
# the time limit of one attempt. A run that needs longer is not lost: 120 s before the limit
# (signal_delay_s) submitit sends USR2, pirl saves a checkpoint, the job is requeued and continues
# from it exactly, up to max_num_timeout times. Preemptions do not count against that limit.
timeout_min: 240
signal_delay_s: 120
max_num_timeout: 20
array_parallelism: 64   # at most this many runs of the sweep at once (be fair to a shared queue)
setup:                  # run in the sbatch script before the job starts
  - export HDF5_USE_FILE_LOCKING=FALSE   # h5py on NFS/Lustre (see DESIGN.md section 8)

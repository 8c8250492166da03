# Hydra's run/sweep layout: everything under outputs/.
run:
  dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
# logs go to stderr (and the job's TASK.log: train.log, solve.log, montecarlo.log) so that --json
# leaves stdout to the JSON document; on stderr the bare message, in the log file with its time
job_logging:
  formatters:
    plain:
      format: '%(message)s'
  handlers:
    console:
      stream: ext://sys.stderr
      formatter: plain
hydra_logging:
  handlers:
    console:
      stream: ext://sys.stderr

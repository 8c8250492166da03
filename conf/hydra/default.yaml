# Hydra's run/sweep layout: everything under outputs/.
run:
  dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
sweep:
  dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
# logs go to stderr (and the job's .log file) so that --json leaves stdout to the JSON document
job_logging:
  handlers:
    console:
      stream: ext://sys.stderr
hydra_logging:
  handlers:
    console:
      stream: ext://sys.stderr

# Snakemake profile for a SLURM cluster, through snakemake-executor-plugin-slurm
# (docs/cluster.md). From the login node, in tmux or screen:
#
#   export RELIGHT_SLURM_PARTITION=<your partition>
#   snakemake --profile profiles/slurm --config scene=NAME
#
# Snakemake then submits one SLURM job per job of the workflow and waits for them. Edit a copy
# of this folder for your site, or override single keys on the command line; a key given on
# the command line replaces that whole key here (`--default-resources x=1` drops the defaults
# below), so change a partition through the environment or an edited copy.
executor: slurm
# At most this many SLURM jobs queued or running at once.
jobs: 100
# Seconds to wait for a job's outputs to show on the shared file system after it ends.
latency-wait: 60
# Resubmit a failed job once; memory below grows with `attempt`, so a job killed for going
# over its memory gets twice as much the second time.
retries: 1
# Go on with independent jobs when one fails; redo jobs a crash left incomplete.
keep-going: true
rerun-incomplete: true
# Name of the jobs in squeue (the plugin appends a run id).
slurm-jobname-prefix: relight
# SLURM's own output of each job goes to .snakemake/slurm_logs/rule_<rule>/<wildcards>/<jobid>.log
# and is deleted when the job succeeds; true keeps them all. The stages' logs stay under
# RESULTS/SCENE/logs/ either way.
slurm-keep-successful-logs: false

# What every job asks for unless its rule or set-resources below says otherwise. The rules in
# workflow/rules/ set mem_mb (MB) and runtime (minutes) sized for a scene of about 100 000
# vertices and 100-150 photos; these defaults cover anything they leave out.
default-resources:
  # Placeholder: an unset variable reaches sbatch as the text "$RELIGHT_SLURM_PARTITION",
  # which SLURM refuses (invalid partition).
  slurm_partition: "$RELIGHT_SLURM_PARTITION"
  # Clusters that bill an account: uncomment (without it the plugin guesses from your jobs).
  # slurm_account: "$RELIGHT_SLURM_ACCOUNT"
  mem_mb: 2000
  runtime: 30

# Cores per job of the multi-threaded stages (their rules say 2, so that a laptop run with
# --cores 2 uses both; a cluster node has more). They reach sbatch as --cpus-per-task.
set-threads:
  synthesize: 8
  sfm: 8
  mvs: 8
  visibility: 8
  transport: 8
  relight: 8
  evaluate: 4

# The heavy stages on the cluster: more time than the rules' defaults, and memory that doubles
# on the retry. Send one to another partition here, e.g. `slurm_partition: bigmem`.
set-resources:
  sfm:
    mem_mb: "8000 * attempt"
    runtime: 240
  mvs:
    mem_mb: "8000 * attempt"
    runtime: 240
  mesh:
    mem_mb: "4000 * attempt"
    runtime: 60
  transport:
    mem_mb: "16000 * attempt"
    runtime: 240
  relight:
    mem_mb: "32000 * attempt"
    runtime: 480
  evaluate:
    mem_mb: "8000 * attempt"
    runtime: 120

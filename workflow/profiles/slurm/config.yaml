# Snakemake 9 profile: the pipeline's DAG on SLURM, one sbatch job per rule job, through the
# official executor plugin (pip install snakemake-executor-plugin-slurm). From the repo root:
#
#   snakemake --profile workflow/profiles/slurm --config raw_mat=../shared/data/G1.mat
#
# Every key is the snakemake option of that name without its dashes. Set as it is here for the
# single-node test SLURM of .ci/local_slurm.sh (2 CPUs, partition debug, no accounting database);
# the lines marked CLUSTER are what a cluster user changes. Any key can be overridden on the
# command line (--jobs 50, --default-resources ... replaces the whole default-resources list).
executor: slurm
jobs: 4                     # CLUSTER: how many jobs may be queued or running at once, e.g. 50
latency-wait: 60            # seconds to wait for a job's outputs to show on a shared filesystem
max-threads: 2              # CLUSTER: the CPUs of one node; rules that ask for all cores get these
default-resources:
  slurm_partition: debug    # CLUSTER: your partition
  # slurm_account: myproj   # CLUSTER: with an accounting database, set this and drop
  #                         #   slurm-no-account below
  mem_mb: 4000              # per job; CLUSTER: raise if your jobs are killed for memory
  runtime: 60               # minutes of wall time per job; CLUSTER: your partition's limit
  cpus_per_task: threads    # the rule's threads (after max-threads); a number here overrides them
# No accounting database (no slurmdbd): job states must come from squeue (with the default,
# sacct, a finished job is never seen as finished and snakemake waits forever), and no account
# is given. (Plugin 2.8.0 accepts slurm-no-account but ignores it: it still asks sacct for an
# account, warns that it found none, and submits without -A.) CLUSTER with slurmdbd: remove
# both lines; sacct is the default status command.
slurm-status-command: squeue
slurm-no-account: true
# First status check this many seconds after a submission (plugin default 40). Keep it below a
# third of the cluster's MinJobAge (scontrol show config), or the plugin falls back to sacct.
slurm-init-seconds-before-status-checks: 10

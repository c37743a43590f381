# Snakemake 9 profile for a workstation: every job runs on this machine. From the repo root:
#
#   snakemake --profile workflow/profiles/local --config raw_mat=../shared/data/G1.mat
#
# Every key is the snakemake option of that name without its dashes; the command line overrides
# any of them (e.g. --cores 2).
cores: all                  # all of this machine's CPUs; rules that ask for all cores get them
printshellcmds: true        # print each shell command before it runs
show-failed-logs: true      # print a failed job's log files

# Local profile: `snakemake --profile profiles/default` == `snakemake --cores 2` on this 2-core machine.
cores: 2
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true

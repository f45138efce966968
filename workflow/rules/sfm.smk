# sfm: structure from motion on the inventory's photos (reconstructed geometry only).
# A checkpoint: the per-photo stages downstream run only for the photos it registered.


checkpoint sfm:
    input:
        inventory=f"{RESULTS}/{{scene}}/inventory.json",
    output:
        model=directory(f"{RESULTS}/{{scene}}/sfm/model"),
        cameras=directory(f"{RESULTS}/{{scene}}/sfm/cameras"),
        report=f"{RESULTS}/{{scene}}/sfm/report.json",
    params:
        options=config["sfm"],
    log:
        f"{RESULTS}/{{scene}}/logs/sfm.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/sfm.tsv"
    threads: 2
    resources:
        mem_mb=8000,
        runtime=120,
    script:
        "../scripts/sfm.py"

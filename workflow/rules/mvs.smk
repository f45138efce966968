# mvs: dense depth maps of the best-registered photos, fusion, Poisson surface.


rule mvs:
    input:
        model=f"{RESULTS}/{{scene}}/sfm/model",
    output:
        fused=f"{RESULTS}/{{scene}}/mvs/fused.ply",
        meshed=f"{RESULTS}/{{scene}}/mvs/meshed.ply",
        report=f"{RESULTS}/{{scene}}/mvs/report.json",
        workspace=temp(directory(f"{RESULTS}/{{scene}}/mvs/workspace")),
    params:
        options=config["mvs"],
    log:
        f"{RESULTS}/{{scene}}/logs/mvs.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/mvs.tsv"
    threads: 2
    resources:
        mem_mb=8000,
        runtime=120,
    script:
        "../scripts/mvs.py"

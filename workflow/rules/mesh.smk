# mesh: crop, clean, simplify and orient the surface into the mesh every later stage reads.


rule mesh:
    input:
        meshed=f"{RESULTS}/{{scene}}/mvs/meshed.ply",
        model=f"{RESULTS}/{{scene}}/sfm/model",
        sfm_report=f"{RESULTS}/{{scene}}/sfm/report.json",
        mvs_report=f"{RESULTS}/{{scene}}/mvs/report.json",
    output:
        mesh=f"{RESULTS}/{{scene}}/mesh/mesh.ply",
        report=f"{RESULTS}/{{scene}}/mesh/report.json",
    params:
        options=config["mesh"],
    log:
        f"{RESULTS}/{{scene}}/logs/mesh.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/mesh.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=30,
    script:
        "../scripts/mesh.py"

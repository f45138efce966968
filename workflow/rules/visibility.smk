# visibility: for every vertex, which world directions the mesh blocks (octahedral map, embree).


rule visibility:
    input:
        mesh=geometry_mesh,
    output:
        visibility=f"{RESULTS}/{{scene}}/visibility/visibility.npz",
    params:
        options=config["visibility"],
    log:
        f"{RESULTS}/{{scene}}/logs/visibility.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/visibility.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    script:
        "../scripts/visibility.py"

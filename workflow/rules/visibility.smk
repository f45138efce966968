# visibility: for every vertex, which world directions the mesh blocks (octahedral map, embree).
# The map resolution is resolved per scene (visibility.resolution: auto picks it from the
# sharpest basis lobe); every later stage reads it from visibility.npz.


rule visibility:
    input:
        mesh=geometry_mesh,
    output:
        visibility=f"{RESULTS}/{{scene}}/visibility/visibility.npz",
        summary=f"{RESULTS}/{{scene}}/visibility/visibility.json",
    params:
        options=visibility_options,
        choice=visibility_choice,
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

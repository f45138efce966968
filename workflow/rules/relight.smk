# transport, relight, envmap, rerender: the inverse renderer and its per-photo outputs.


rule transport:
    input:
        mesh=geometry_mesh,
        samples=f"{RESULTS}/{{scene}}/samples/samples.npz",
        visibility=f"{RESULTS}/{{scene}}/visibility/visibility.npz",
    output:
        transport=f"{RESULTS}/{{scene}}/transport/transport.npz",
    params:
        options=config["transport"],
        reflectance=scene_reflectance,
        base_dir=scene_dir,
    log:
        f"{RESULTS}/{{scene}}/logs/transport.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/transport.tsv"
    threads: 2
    resources:
        mem_mb=16000,
        runtime=120,
    script:
        "../scripts/transport.py"


rule relight:
    input:
        mesh=geometry_mesh,
        samples=f"{RESULTS}/{{scene}}/samples/samples.npz",
        transport=f"{RESULTS}/{{scene}}/transport/transport.npz",
    output:
        model=f"{RESULTS}/{{scene}}/relight/model.npz",
        materials=f"{RESULTS}/{{scene}}/relight/materials.ply",
        metrics=f"{RESULTS}/{{scene}}/relight/metrics.json",
    params:
        options=config["inverse"],
        footprint_scale=config["samples"]["footprint_scale"],
        reflectance=scene_reflectance,
        base_dir=scene_dir,
    log:
        f"{RESULTS}/{{scene}}/logs/relight.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/relight.tsv"
    threads: 2
    resources:
        mem_mb=16000,
        runtime=240,
    script:
        "../scripts/relight.py"


rule envmap:
    input:
        model=f"{RESULTS}/{{scene}}/relight/model.npz",
    output:
        envmap=f"{RESULTS}/{{scene}}/relight/{{photo}}.exr",
    params:
        height=config["relight"]["envmap_height"],
    log:
        f"{RESULTS}/{{scene}}/logs/envmap/{{photo}}.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    script:
        "../scripts/envmap.py"


rule rerender:
    input:
        unpack(geometry_files),
        model=f"{RESULTS}/{{scene}}/relight/model.npz",
        visibility=f"{RESULTS}/{{scene}}/visibility/visibility.npz",
        image=f"{RESULTS}/{{scene}}/images/{{photo}}.exr",
        mask=f"{RESULTS}/{{scene}}/images/{{photo}}.mask.png",
    output:
        figure=f"{RESULTS}/{{scene}}/relight/rerender/{{photo}}.png",
        render=f"{RESULTS}/{{scene}}/relight/rerender/{{photo}}.exr",
        metrics=f"{RESULTS}/{{scene}}/relight/rerender/{{photo}}.json",
    log:
        f"{RESULTS}/{{scene}}/logs/rerender/{{photo}}.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/rerender/{{photo}}.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    script:
        "../scripts/rerender.py"


rule rerender_summary:
    input:
        per_photo_rerender_metrics,
    output:
        summary=f"{RESULTS}/{{scene}}/relight/rerender.json",
    log:
        f"{RESULTS}/{{scene}}/logs/rerender_summary.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    script:
        "../scripts/rerender_summary.py"

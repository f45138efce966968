# Synthetic scenes: photos rendered by Mitsuba 3 with ground truth (scenes with a synthetic: block).


rule synthesize:
    output:
        manifest=f"{RESULTS}/{{scene}}/synthetic/manifest.json",
        mesh=f"{RESULTS}/{{scene}}/synthetic/mesh.ply",
        truth=f"{RESULTS}/{{scene}}/synthetic/truth.npz",
        photos=directory(f"{RESULTS}/{{scene}}/synthetic/photos"),
        masks=directory(f"{RESULTS}/{{scene}}/synthetic/masks"),
        envmaps=directory(f"{RESULTS}/{{scene}}/synthetic/envmaps"),
        cameras=directory(f"{RESULTS}/{{scene}}/synthetic/sparse"),
    params:
        options=synthetic_options,
        base_dir=scene_dir,
    log:
        f"{RESULTS}/{{scene}}/logs/synthesize.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/synthesize.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=60,
    script:
        "../scripts/synthesize.py"

# export: the relit asset for other tools (relight.export), under results/<scene>/export/.


rule export_envmap:
    input:
        envmap=f"{RESULTS}/{{scene}}/relight/{{photo}}.exr",
    output:
        exr=f"{RESULTS}/{{scene}}/export/envmaps/{{photo}}.exr",
        png=f"{RESULTS}/{{scene}}/export/envmaps/{{photo}}.png",
        info=f"{RESULTS}/{{scene}}/export/envmaps/{{photo}}.json",
    log:
        f"{RESULTS}/{{scene}}/logs/export/envmaps/{{photo}}.log",
    script:
        "../scripts/export_envmap.py"


rule export:
    input:
        model=f"{RESULTS}/{{scene}}/relight/model.npz",
        mesh=geometry_mesh,
    output:
        glb=f"{RESULTS}/{{scene}}/export/model.glb",
        ply=f"{RESULTS}/{{scene}}/export/model.ply",
        manifest=f"{RESULTS}/{{scene}}/export/manifest.json",
    log:
        f"{RESULTS}/{{scene}}/logs/export.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/export.tsv"
    script:
        "../scripts/export.py"

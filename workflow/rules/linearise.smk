# linearise: decode each photo to linear RGB, mask overexposed and invalid pixels, apply the user mask.


rule linearise:
    input:
        unpack(linearise_inputs),
        inventory=f"{RESULTS}/{{scene}}/inventory.json",
    output:
        image=f"{RESULTS}/{{scene}}/images/{{photo}}.exr",
        mask=f"{RESULTS}/{{scene}}/images/{{photo}}.mask.png",
        stats=f"{RESULTS}/{{scene}}/images/{{photo}}.json",
    params:
        encoding=scene_encoding,
        options=config["linearise"],
    log:
        f"{RESULTS}/{{scene}}/logs/linearise/{{photo}}.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/linearise/{{photo}}.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    script:
        "../scripts/linearise.py"

# samples: every vertex projected into every photo: linear RGB, view direction, confidence.


rule samples_photo:
    input:
        unpack(geometry_files),
        image=f"{RESULTS}/{{scene}}/images/{{photo}}.exr",
        mask=f"{RESULTS}/{{scene}}/images/{{photo}}.mask.png",
    output:
        samples=f"{RESULTS}/{{scene}}/samples/per_photo/{{photo}}.npz",
    params:
        options=config["samples"],
    log:
        f"{RESULTS}/{{scene}}/logs/samples/{{photo}}.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/samples/{{photo}}.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    script:
        "../scripts/samples_photo.py"


rule samples:
    input:
        per_photo_samples,
    output:
        samples=f"{RESULTS}/{{scene}}/samples/samples.npz",
    log:
        f"{RESULTS}/{{scene}}/logs/samples.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/samples.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=15,
    script:
        "../scripts/samples_gather.py"

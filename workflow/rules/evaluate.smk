# evaluate: error measures against the ground truth of synthetic scenes (DESIGN.md section 6).


rule evaluate:
    input:
        model=f"{RESULTS}/{{scene}}/relight/model.npz",
        mesh=geometry_mesh,
        visibility=f"{RESULTS}/{{scene}}/visibility/visibility.npz",
        synthetic=f"{RESULTS}/{{scene}}/synthetic/manifest.json",
    output:
        evaluation=f"{RESULTS}/{{scene}}/evaluation/evaluation.json",
        figures=directory(f"{RESULTS}/{{scene}}/evaluation/figures"),
    log:
        f"{RESULTS}/{{scene}}/logs/evaluate.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/evaluate.tsv"
    threads: 2
    resources:
        mem_mb=8000,
        runtime=60,
    script:
        "../scripts/evaluate.py"

# report: one self-contained HTML page per scene (relight.report), results/<scene>/report/.


rule report:
    input:
        unpack(report_inputs),
    output:
        report=f"{RESULTS}/{{scene}}/report/report.html",
    params:
        stems=photo_stems,
        geometry=report_geometry,
        size=config["report"]["size"],
        benchmarks=f"{RESULTS}/{{scene}}/benchmarks",
    log:
        f"{RESULTS}/{{scene}}/logs/report.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/report.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=30,
    script:
        "../scripts/report.py"

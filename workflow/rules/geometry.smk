# Given geometry: validate the mesh (vertex order kept), compute normals, copy the camera model.
# Scenes with reconstructed geometry read mesh/mesh.ply and sfm/cameras instead (sfm/mvs/mesh.smk).


rule geometry_given:
    input:
        unpack(given_geometry_inputs),
    output:
        mesh=f"{RESULTS}/{{scene}}/geometry/mesh.ply",
        cameras=directory(f"{RESULTS}/{{scene}}/geometry/cameras"),
        report=f"{RESULTS}/{{scene}}/geometry/report.json",
    params:
        cameras_dir=given_cameras_dir,
    log:
        f"{RESULTS}/{{scene}}/logs/geometry_given.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/geometry_given.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    script:
        "../scripts/geometry_given.py"

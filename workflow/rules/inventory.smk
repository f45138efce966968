# Inventory: which photos of the scene are usable (decodable, masked consistently, with a camera).
# A checkpoint: the per-photo rules downstream are planned from its output.


checkpoint inventory:
    input:
        unpack(inventory_inputs),
    output:
        inventory=f"{RESULTS}/{{scene}}/inventory.json",
    params:
        sources=inventory_params,
        on_unreadable=config["on_unreadable_photo"],
    log:
        f"{RESULTS}/{{scene}}/logs/inventory.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/inventory.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    script:
        "../scripts/inventory.py"

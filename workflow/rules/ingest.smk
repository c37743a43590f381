# Raw data: place G1.mat (copied from config raw_mat, else downloaded; sha256 verified) and
# convert its nine arrays into validated CSV logs plus the dataset description.

if DATASET["source"] == "g1_mat":

    # Where the file came from does not change it (its sha256 is pinned), so the source is read
    # at run time in a run: block, not as a param: passing raw_mat or not reruns nothing.
    rule fetch_raw_data:
        input:
            module_files("ingest"),
        output:
            "data/raw/G1.mat",
        log:
            RES.log("fetch_raw_data"),
        benchmark:
            RES.benchmark("fetch_raw_data")
        resources:
            mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
            runtime=5,  # minutes
        params:
            url=config["raw_url"],
            sha256=config["raw_sha256"],
        run:
            source = f"--source {config['raw_mat']!r}" if config.get("raw_mat") else ""
            shell(
                "python -m mixedplatoon.data.ingest fetch --out {output} --sha256 {params.sha256}"
                " {source} --url {params.url} 2>&1 | tee {log}"
            )

    rule convert_raw_data:
        input:
            mat="data/raw/G1.mat",
            code=module_files("ingest"),
        output:
            dataset_files(),
        log:
            RES.log("convert_raw_data"),
        benchmark:
            RES.benchmark("convert_raw_data")
        resources:
            mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
            runtime=5,  # minutes
        params:
            name=DATASET["name"],
            train=" ".join(DATASET["train"]),
            test=" ".join(DATASET["test"]),
            sample_limits=json.dumps(DATASET.get("sample_limits", {}), sort_keys=True),
            out_dir=folder_of(0),
        shell:
            "python -m mixedplatoon.data.ingest convert --mat {input.mat} --out-dir {params.out_dir}"
            " --name {params.name} --train {params.train} --test {params.test}"
            " --sample-limits {params.sample_limits:q} 2>&1 | tee {log}"

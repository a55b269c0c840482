# Scrapes every process of every apex run that writes its target groups to /srv/apex/targets:
# set `[metrics] file_sd_dir = "/srv/apex/targets"` in the runs' config (and `--file-sd-dir` on
# remote actors and relays). Each process writes <run-id>-<run>-<role>.json there when its
# /metrics is up, with labels job="apex", role="replay|learner|actor-<i>|actor|relay",
# run="<run-dir name>" and run_id="<run id>", and removes it when it stops cleanly (one that
# crashed stays, and is reported down). A file_sd glob may hold a `*` only in its last element:
# for one run without file_sd_dir, list its <run-dir>/endpoints/*.json instead.
global:
  scrape_interval: 5s
  evaluation_interval: 15s
# Recording rules and the alerts a lab would page on (prometheus/rules.yml says which).
rule_files: ["prometheus/rules.yml"]
scrape_configs:
  - job_name: apex
    file_sd_configs:
      - files: ["/srv/apex/targets/*.json"]
        refresh_interval: 10s

# Scrapes every process of every apex run under /srv/apex/runs (adjust the glob): each process
# writes a file_sd target group to <run-dir>/endpoints/<role>.json when its /metrics is up, with
# labels job="apex", role="replay|learner|actor-<i>" and run="<run-dir name>".
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: apex
    file_sd_configs:
      - files: ["/srv/apex/runs/*/endpoints/*.json"]
        refresh_interval: 10s

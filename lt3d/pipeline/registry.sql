-- The run registry: <store>/registry.duckdb. One row per benchmark run, per stage of a run, per
-- evaluated method and per metric value. Written only by lt3d.pipeline.registry (short write
-- connections); read by `lt3d runs` and the report views.
create table if not exists runs (
    run_id        varchar primary key,   -- 'r' + UTC time + 6 hex, sortable by start
    config_name   varchar not null,
    config_hash   varchar not null,      -- 16 hex of the canonical config JSON
    config_json   varchar not null,
    code_version  varchar not null,      -- lt3d version (+ git commit when known)
    dataset       varchar,
    fingerprint   varchar,
    calibrate_split varchar,
    evaluate_split  varchar,
    detector_keys varchar,               -- JSON {role: cache key}
    started_at    timestamptz not null,
    ended_at      timestamptz,
    status        varchar not null,      -- running | completed | failed | interrupted
    error         varchar,
    report_path   varchar
);
create table if not exists run_stages (
    run_id   varchar not null,
    seq      integer not null,           -- order within the run
    stage    varchar not null,           -- ingest | detect | calibrate | fuse | evaluate | report | check
    slot     varchar not null,           -- e.g. detect:camera_2d:mini_val, fuse:mmlf, evaluate:mmlf:lt3d
    key      varchar,                    -- artifact key
    status   varchar not null,           -- computed | cached | resumed (...) | failed
    reason   varchar not null,           -- why: which input key changed, or 'unchanged'
    seconds  double not null,
    inputs_json varchar not null,        -- JSON of the key inputs
    ended_at timestamptz,                -- when the stage ended (stages run one at a time)
    primary key (run_id, seq)
);
-- Registries made before ended_at existed get the column (null in their old rows).
alter table run_stages add column if not exists ended_at timestamptz;
create table if not exists run_methods (
    run_id   varchar not null,
    method   varchar not null,           -- lidar-only, mmlf, mmf, ...
    preset   varchar not null,           -- evaluation preset
    detections_key varchar not null,     -- the evaluated 3D detections (cache key)
    evaluation_key varchar not null,     -- <store>/evaluations/<key>/
    calibration_key varchar,
    primary key (run_id, method, preset)
);
create table if not exists run_metrics (
    run_id     varchar not null,
    method     varchar not null,
    preset     varchar not null,
    metric     varchar not null,         -- see lt3d.pipeline.registry.flatten_summary
    class_name varchar,                  -- null for means
    group_name varchar,                  -- All / Many / Medium / Few for group means
    lca        integer,                  -- 0 / 1 / 2 (null where not hierarchical)
    dist_th_m  double,                   -- matching threshold (null for threshold means)
    value      double                    -- NaN kept (undefined TP errors)
);

-- scores_in_unit_interval: detections whose score is not a number in [0, 1] (below 0, above 1,
-- NaN or null), 3D and 2D entries.
-- Returns one row per offending detection: table_name, detector_key, sample_token,
-- sample_data_token (2D only), detection_index, class_name, score. Empty means pass.
with

boxes as (
    select
        'detections' as table_name, detector_key, sample_token,
        null::varchar as sample_data_token, detection_index, class_name, score
    from detections
    union all
    select
        'detections_2d' as table_name, detector_key, sample_token, sample_data_token,
        detection_index, class_name, score
    from detections_2d
),

-- final ------------------------------------------------------------------------------------
final as (
    select *
    from boxes
    -- NaN compares greater than every number in DuckDB, so "score <= 1" also rejects it
    where not coalesce(score >= 0 and score <= 1 and not isnan(score), false)
)

select * from final
order by table_name, detector_key, sample_token, sample_data_token, detection_index

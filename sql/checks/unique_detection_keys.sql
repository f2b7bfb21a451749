-- unique_detection_keys: detection keys that occur more than once: (detector_key, sample_token,
-- detection_index) in detections and (detector_key, sample_data_token, detection_index) in
-- detections_2d (a 2D detection_index is its position in its image's list).
-- Returns one row per duplicated key: table_name, detector_key, token (sample_token for 3D,
-- sample_data_token for 2D), detection_index, num_rows. Empty means pass.
with

keys as (
    select 'detections' as table_name, detector_key, sample_token as token, detection_index
    from detections
    union all
    select 'detections_2d' as table_name, detector_key, sample_data_token as token,
        detection_index
    from detections_2d
),

-- final ------------------------------------------------------------------------------------
final as (
    select table_name, detector_key, token, detection_index, count(*) as num_rows
    from keys
    group by table_name, detector_key, token, detection_index
    having count(*) > 1
)

select * from final
order by table_name, detector_key, token, detection_index

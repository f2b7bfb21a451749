-- detection_samples_in_dataset: detections whose sample is not a sample of the entry's dataset
-- (3D and 2D entries; for 2D also the image, which must be a key-frame sensor record of that
-- sample).
-- Returns one row per offending detection: table_name, detector_key, dataset, sample_token,
-- sample_data_token (2D only), detection_index, problem. Empty means pass.
with

boxes_3d as (
    select detector_key, dataset, sample_token, detection_index from detections
),

boxes_2d as (
    select detector_key, dataset, sample_token, sample_data_token, detection_index
    from detections_2d
),

-- steps ------------------------------------------------------------------------------------
missing_3d as (
    select
        'detections' as table_name, b.detector_key, b.dataset, b.sample_token,
        null::varchar as sample_data_token, b.detection_index,
        'sample not in dataset' as problem
    from boxes_3d as b
    anti join samples as s on b.dataset = s.dataset and b.sample_token = s.sample_token
),

missing_2d_sample as (
    select
        'detections_2d' as table_name, b.detector_key, b.dataset, b.sample_token,
        b.sample_data_token, b.detection_index, 'sample not in dataset' as problem
    from boxes_2d as b
    anti join samples as s on b.dataset = s.dataset and b.sample_token = s.sample_token
),

missing_2d_image as (
    select
        'detections_2d' as table_name, b.detector_key, b.dataset, b.sample_token,
        b.sample_data_token, b.detection_index, 'image not a sensor record of the sample'
            as problem
    from boxes_2d as b
    semi join samples as s on b.dataset = s.dataset and b.sample_token = s.sample_token
    anti join sensors as r
        on b.dataset = r.dataset and b.sample_token = r.sample_token
        and b.sample_data_token = r.sample_data_token
),

-- final ------------------------------------------------------------------------------------
final as (
    select * from missing_3d
    union all
    select * from missing_2d_sample
    union all
    select * from missing_2d_image
)

select * from final
order by table_name, detector_key, sample_token, sample_data_token, detection_index

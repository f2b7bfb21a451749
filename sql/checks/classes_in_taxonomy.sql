-- classes_in_taxonomy: detection classes that are not classes of the entry's taxonomy (the
-- manifest's detector taxonomy, nuscenes-lt3d when it names none), 3D and 2D entries.
-- Returns one row per offending (table, detector_key, class_name): table_name, detector_key,
-- taxonomy, class_name, num_rows. Empty means pass.
with

entries as (
    select detector_key, coalesce(taxonomy, 'nuscenes-lt3d') as taxonomy
    from detection_entries
),

boxes as (
    select 'detections' as table_name, detector_key, class_name from detections
    union all
    select 'detections_2d' as table_name, detector_key, class_name from detections_2d
),

-- steps ------------------------------------------------------------------------------------
classes as (
    select b.table_name, b.detector_key, e.taxonomy, b.class_name, count(*) as num_rows
    from boxes as b
    inner join entries as e on b.detector_key = e.detector_key
    group by b.table_name, b.detector_key, e.taxonomy, b.class_name
),

-- final ------------------------------------------------------------------------------------
final as (
    select c.*
    from classes as c
    anti join taxonomy as t on c.taxonomy = t.taxonomy and c.class_name = t.class_name
)

select * from final
order by table_name, detector_key, class_name

-- calibration_params: the calibrated fusion parameters used by the methods of one run: one row
-- per method x parameter x class (class_name null for scalar parameters such as w), from the
-- calibration artifact the run recorded for the method (run_methods.calibration_key).
-- Returns: method, preset, calibration_key, accepted, param, class_name, group_name, value.
-- Parameters: $run_id.
with

run_calibrations as (
    select method, preset, calibration_key
    from run_methods
    where run_id = $run_id and calibration_key is not null
),

classes as (
    select class_name, group_name, class_order
    from taxonomy
    where taxonomy = 'nuscenes-lt3d'
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        r.method,
        r.preset,
        r.calibration_key,
        p.accepted,
        p.param,
        p.class_name,
        c.group_name,
        p.value,
        c.class_order
    from run_calibrations as r
    inner join calibration_params as p on r.calibration_key = p.calibration_key
    left join classes as c on p.class_name = c.class_name
)

select * exclude (class_order) from final
order by method, preset, param, class_order nulls first, class_name

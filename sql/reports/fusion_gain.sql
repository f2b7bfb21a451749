-- fusion_gain: per-class AP gain of each fused method over the LiDAR-only baseline (method
-- 'lidar-only') of the same run and preset, at each LCA level (ap_mean: mean over thresholds).
-- Returns: method, class_name, group_name, lca, ap_lidar, ap_fused, gain (= ap_fused - ap_lidar)
--   for every method of the run other than lidar-only.
-- Parameters: $run_id, $preset (e.g. lt3d).
with

class_aps as (
    select method, class_name, lca, value
    from metrics
    where run_id = $run_id and preset = $preset and metric = 'ap_mean'
),

run_taxonomy as (
    -- the run's taxonomy: av2-lt3d when its classes are AV2 ones, else nuscenes-lt3d
    select case when count(*) > 0 then 'av2-lt3d' else 'nuscenes-lt3d' end as taxonomy
    from taxonomy as t
    inner join (select distinct class_name from class_aps) as m on t.class_name = m.class_name
    where t.taxonomy = 'av2-lt3d'
),

classes as (
    select class_name, group_name, class_order
    from taxonomy
    where taxonomy = (select taxonomy from run_taxonomy)
),

-- steps ------------------------------------------------------------------------------------
baseline as (
    select class_name, lca, value as ap_lidar
    from class_aps
    where method = 'lidar-only'
),

fused as (
    select method, class_name, lca, value as ap_fused
    from class_aps
    where method <> 'lidar-only'
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        f.method,
        f.class_name,
        c.group_name,
        f.lca,
        b.ap_lidar,
        f.ap_fused,
        f.ap_fused - b.ap_lidar as gain,
        c.class_order
    from fused as f
    inner join baseline as b on f.class_name = b.class_name and f.lca = b.lca
    left join classes as c on f.class_name = c.class_name
)

select * exclude (class_order) from final
order by method, lca, class_order nulls last, class_name

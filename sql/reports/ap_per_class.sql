-- ap_per_class: per-class AP of one method of one run at each LCA level: the mean over the
-- matching thresholds (ap_mean, as the LT3D tables report it) and the AP at each threshold,
-- with the class's superclass and frequency group (nuscenes-lt3d taxonomy; av2-lt3d for an AV2 run) and its number of
-- evaluated GT boxes (eval_gt, after the evaluation's filters).
-- Returns: class_name, superclass, group_name, num_gt, lca, ap_mean, ap_0_5m, ap_1_0m,
--   ap_2_0m, ap_4_0m (one row per class and LCA level, by LCA then taxonomy order).
-- Parameters: $run_id, $method (e.g. lidar-only, mmlf), $preset (e.g. lt3d).
with

run_method as (
    select evaluation_key
    from run_methods
    where run_id = $run_id and method = $method and preset = $preset
),

run_metrics as (
    select metric, class_name, lca, dist_th_m, value
    from metrics
    where run_id = $run_id and method = $method and preset = $preset
        and metric in ('ap', 'ap_mean')
),

run_taxonomy as (
    -- the run's taxonomy: av2-lt3d when its classes are AV2 ones, else nuscenes-lt3d
    select case when count(*) > 0 then 'av2-lt3d' else 'nuscenes-lt3d' end as taxonomy
    from taxonomy as t
    inner join (select distinct class_name from run_metrics) as m on t.class_name = m.class_name
    where t.taxonomy = 'av2-lt3d'
),

classes as (
    select class_name, superclass, group_name, class_order
    from taxonomy
    where taxonomy = (select taxonomy from run_taxonomy)
),

gt_counts as (
    select class_name, count(*) as num_gt
    from (
        select g.class_name
        from eval_gt as g
        inner join run_method as m on g.evaluation_key = m.evaluation_key
        union all
        -- an AV2 preset's evaluated GT (av2's per-box table)
        select g.category as class_name
        from av2_eval_gt as g
        inner join run_method as m on g.evaluation_key = m.evaluation_key
        where g.is_evaluated
    )
    group by class_name
),

-- steps ------------------------------------------------------------------------------------
per_threshold as (
    select
        class_name,
        lca,
        max(value) filter (where dist_th_m = 0.5) as ap_0_5m,
        max(value) filter (where dist_th_m = 1.0) as ap_1_0m,
        max(value) filter (where dist_th_m = 2.0) as ap_2_0m,
        max(value) filter (where dist_th_m = 4.0) as ap_4_0m
    from run_metrics
    where metric = 'ap'
    group by class_name, lca
),

means as (
    select class_name, lca, value as ap_mean
    from run_metrics
    where metric = 'ap_mean'
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        m.class_name,
        c.superclass,
        c.group_name,
        coalesce(g.num_gt, 0) as num_gt,
        m.lca,
        m.ap_mean,
        t.ap_0_5m,
        t.ap_1_0m,
        t.ap_2_0m,
        t.ap_4_0m,
        c.class_order
    from means as m
    left join per_threshold as t on m.class_name = t.class_name and m.lca = t.lca
    left join classes as c on m.class_name = c.class_name
    left join gt_counts as g on m.class_name = g.class_name
)

select * exclude (class_order) from final
order by lca, class_order nulls last, class_name

-- run_compare: per-class AP of two runs side by side (ap_mean, mean over thresholds, every LCA
-- level) for each method and preset, with delta = ap_b - ap_a (null where one run lacks it).
-- Returns: method, preset, class_name, group_name, lca, ap_a, ap_b, delta.
-- Parameters: $run_a, $run_b (run ids).
with

a as (
    select method, preset, class_name, lca, value
    from metrics
    where run_id = $run_a and metric = 'ap_mean'
),

b as (
    select method, preset, class_name, lca, value
    from metrics
    where run_id = $run_b and metric = 'ap_mean'
),

run_taxonomy as (
    -- the runs' taxonomy: av2-lt3d when their classes are AV2 ones, else nuscenes-lt3d
    select case when count(*) > 0 then 'av2-lt3d' else 'nuscenes-lt3d' end as taxonomy
    from taxonomy as t
    inner join (select class_name from a union select class_name from b) as m
        on t.class_name = m.class_name
    where t.taxonomy = 'av2-lt3d'
),

classes as (
    select class_name, group_name, class_order
    from taxonomy
    where taxonomy = (select taxonomy from run_taxonomy)
),

-- steps ------------------------------------------------------------------------------------
joined as (
    select
        coalesce(a.method, b.method) as method,
        coalesce(a.preset, b.preset) as preset,
        coalesce(a.class_name, b.class_name) as class_name,
        coalesce(a.lca, b.lca) as lca,
        a.value as ap_a,
        b.value as ap_b
    from a
    full outer join b
        on a.method = b.method and a.preset = b.preset and a.class_name = b.class_name
        and a.lca = b.lca
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        j.method,
        j.preset,
        j.class_name,
        c.group_name,
        j.lca,
        j.ap_a,
        j.ap_b,
        j.ap_b - j.ap_a as delta,
        c.class_order
    from joined as j
    left join classes as c on j.class_name = c.class_name
)

select * exclude (class_order) from final
order by method, preset, lca, class_order nulls last, class_name

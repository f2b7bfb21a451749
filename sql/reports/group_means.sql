-- group_means: mean AP per frequency group (Many / Medium / Few, and All) of every method of
-- one run, at each LCA level, as the evaluation reported it (registry metric group_map), with
-- the number of taxonomy classes in the group.
-- Returns: method, group_name, lca, map, num_classes (by method, group, LCA).
-- Parameters: $run_id, $preset (e.g. lt3d).
with

group_metrics as (
    select method, group_name, lca, value
    from metrics
    where run_id = $run_id and preset = $preset and metric = 'group_map'
),

run_taxonomy as (
    -- the run's taxonomy: av2-lt3d when its classes are AV2 ones, else nuscenes-lt3d
    select case when count(*) > 0 then 'av2-lt3d' else 'nuscenes-lt3d' end as taxonomy
    from taxonomy as t
    inner join (
        select distinct class_name from metrics where run_id = $run_id and preset = $preset
    ) as m on t.class_name = m.class_name
    where t.taxonomy = 'av2-lt3d'
),

classes as (
    select class_name, group_name
    from taxonomy
    where taxonomy = (select taxonomy from run_taxonomy)
),

-- steps ------------------------------------------------------------------------------------
group_sizes as (
    select group_name, count(*) as num_classes
    from classes
    group by group_name
    union all
    select 'All' as group_name, count(*) as num_classes
    from classes
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        m.method,
        m.group_name,
        m.lca,
        m.value as map,
        s.num_classes,
        case m.group_name when 'All' then 0 when 'Many' then 1 when 'Medium' then 2
            when 'Few' then 3 else 4 end as group_order
    from group_metrics as m
    left join group_sizes as s on m.group_name = s.group_name
)

select * exclude (group_order) from final
order by method, group_order, lca

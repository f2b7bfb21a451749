-- recall_by_visibility: recall of the GT at the evaluation's TP threshold (dist_th_tp, LCA 0)
-- per nuScenes visibility level, per class and over all classes ('(all)'), for one method of
-- one run: num_matched / num_gt over the evaluated GT (eval_gt), null where a level has no GT.
-- Returns: visibility_level, class_name, num_gt, num_matched, recall (every level x every
--   class with evaluated GT, and '(all)').
-- Parameters: $run_id, $method (e.g. lidar-only, mmlf), $preset (e.g. lt3d).
with

run_method as (
    select evaluation_key
    from run_methods
    where run_id = $run_id and method = $method and preset = $preset
),

evaluation as (
    select e.evaluation_key, e.dist_th_tp
    from evaluations as e
    inner join run_method as m on e.evaluation_key = m.evaluation_key
),

levels as (
    select * from (values ('v0-40'), ('v40-60'), ('v60-80'), ('v80-100'))
        as v (visibility_level)
),

gt_boxes as (
    select
        g.class_name,
        g.visibility_level,
        case e.dist_th_tp
            when 0.5 then g.matched_0_5m
            when 1 then g.matched_1_0m
            when 2 then g.matched_2_0m
            when 4 then g.matched_4_0m
        end as matched
    from eval_gt as g
    inner join evaluation as e on g.evaluation_key = e.evaluation_key
),

-- steps ------------------------------------------------------------------------------------
class_names as (
    select distinct class_name from gt_boxes
    union all
    select '(all)' as class_name
),

counts as (
    select
        visibility_level,
        coalesce(class_name, '(all)') as class_name,
        count(*) as num_gt,
        count(*) filter (where matched) as num_matched
    from gt_boxes
    group by grouping sets ((visibility_level, class_name), (visibility_level))
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        l.visibility_level,
        c.class_name,
        coalesce(n.num_gt, 0) as num_gt,
        coalesce(n.num_matched, 0) as num_matched,
        n.num_matched::double / n.num_gt::double as recall
    from levels as l
    cross join class_names as c
    left join counts as n
        on l.visibility_level = n.visibility_level and c.class_name = n.class_name
)

select * from final
order by visibility_level, class_name = '(all)' desc, class_name

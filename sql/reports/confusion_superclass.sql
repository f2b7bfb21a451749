-- confusion_superclass: confusion within each superclass for one method of one run (the
-- evaluation's breakdown_confusion: each prediction matched greedily within 2 m to the nearest
-- GT of its superclass; fraction = count / predictions matched to GT of gt_class).
-- Returns: superclass, gt_class, pred_class, count, fraction (NaN where gt_class has no match),
--   is_correct (pred_class = gt_class). Empty if the evaluation has no confusion breakdown.
-- Parameters: $run_id, $method (e.g. lidar-only, mmlf), $preset (e.g. lt3d).
with

run_method as (
    select evaluation_key
    from run_methods
    where run_id = $run_id and method = $method and preset = $preset
),

confusion as (
    select c.superclass, c.gt_class, c.pred_class, c."count", c.fraction
    from breakdown_confusion as c
    inner join run_method as m on c.evaluation_key = m.evaluation_key
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        superclass,
        gt_class,
        pred_class,
        "count",
        fraction,
        gt_class = pred_class as is_correct
    from confusion
)

select * from final
order by superclass, gt_class, pred_class

-- ap_by_distance: per-class AP (LCA 0, mean over the four matching thresholds) in each
-- ego-distance bin [bin_lo_m, bin_hi_m): 10 m bins up to the class's evaluation range (the last
-- ends at the range: 0-10 ... 40-50 m for a car at 50 m, 20-30 m last for a barrier at 30 m, as
-- lt3d.metrics.breakdowns.distance_bins) and all distances (0-inf), for one method of one run,
-- computed from the evaluation's per-box tables.
-- In a bin, the GT are the eval_gt rows whose ego_dist_m lies in it, the predictions the
-- eval_detections rows whose ego_dist_m lies in it, and a prediction is a TP at a threshold iff
-- the evaluation matched it there (LCA 0) to a GT of the same bin. The matching is the full
-- evaluation's (not redone within the bin, unlike lt3d.metrics.breakdowns.ap_by_distance), so
-- the 0-inf bin equals the evaluation's mean_dist_aps exactly. AP is the devkit's 101-point
-- interpolated AP with the evaluation's min_recall / min_precision (see ap_from_detections.sql).
-- Returns: bin_lo_m, bin_hi_m, class_name, num_gt, num_pred, ap (one row per bin and class with
-- GT or predictions in the bin).
-- Parameters: $run_id, $method (e.g. lidar-only, mmlf), $preset (e.g. lt3d).
with

run_method as (
    select evaluation_key
    from run_methods
    where run_id = $run_id and method = $method and preset = $preset
),

evaluation as (
    select e.evaluation_key, e.min_recall, e.min_precision
    from evaluations as e
    inner join run_method as m on e.evaluation_key = m.evaluation_key
),

class_ranges as (
    select r.class_name, r.range_m
    from evaluation_class_ranges as r
    inner join run_method as m on r.evaluation_key = m.evaluation_key
),

-- per class: [10 k, min(10 (k + 1), range)) while 10 k < range, and [0, inf)
bins as (
    select
        r.class_name,
        (10 * g.k)::double as bin_lo_m,
        least(10.0 * (g.k + 1), r.range_m)::double as bin_hi_m
    from class_ranges as r
    cross join range(1000) as g (k)
    where 10.0 * g.k < r.range_m
    union all
    select class_name, 0.0::double as bin_lo_m, 'infinity'::double as bin_hi_m
    from class_ranges
),

thresholds as (
    select * from (values (0.5::double), (1.0::double), (2.0::double), (4.0::double))
        as t (dist_th_m)
),

gt_boxes as (
    select g.annotation_token, g.class_name, g.ego_dist_m
    from eval_gt as g
    inner join run_method as m on g.evaluation_key = m.evaluation_key
),

pred_boxes as (
    select d.*
    from eval_detections as d
    inner join run_method as m on d.evaluation_key = m.evaluation_key
),

-- steps: boxes per bin and threshold -------------------------------------------------------
gt as (
    select b.bin_lo_m, b.bin_hi_m, g.class_name, count(*) as num_gt
    from gt_boxes as g
    inner join bins as b
        on g.class_name = b.class_name and g.ego_dist_m >= b.bin_lo_m
        and g.ego_dist_m < b.bin_hi_m
    group by b.bin_lo_m, b.bin_hi_m, g.class_name
),

predictions as (
    select
        b.bin_lo_m,
        b.bin_hi_m,
        t.dist_th_m,
        p.class_name,
        p.score,
        p."row",
        case t.dist_th_m
            when 0.5 then p.gt_token_0_5m
            when 1 then p.gt_token_1_0m
            when 2 then p.gt_token_2_0m
            when 4 then p.gt_token_4_0m
        end as gt_token
    from pred_boxes as p
    inner join bins as b
        on p.class_name = b.class_name and p.ego_dist_m >= b.bin_lo_m
        and p.ego_dist_m < b.bin_hi_m
    cross join thresholds as t
),

labelled as (
    select
        p.bin_lo_m,
        p.bin_hi_m,
        p.dist_th_m,
        p.class_name,
        p.score,
        p."row",
        coalesce(g.ego_dist_m >= p.bin_lo_m and g.ego_dist_m < p.bin_hi_m, false) as is_tp
    from predictions as p
    left join gt_boxes as g on p.gt_token = g.annotation_token
),

-- ranks in processing order (score descending; among equal scores the larger row first)
ranked as (
    select
        bin_lo_m,
        bin_hi_m,
        dist_th_m,
        class_name,
        is_tp,
        row_number() over (
            partition by bin_lo_m, bin_hi_m, dist_th_m, class_name
            order by score desc, "row" desc
        ) as k
    from labelled
),

true_positives as (
    select
        bin_lo_m,
        bin_hi_m,
        dist_th_m,
        class_name,
        k,
        row_number() over (
            partition by bin_lo_m, bin_hi_m, dist_th_m, class_name order by k
        ) as tp
    from ranked
    where is_tp
),

curves as (
    select
        c.bin_lo_m,
        c.bin_hi_m,
        t.dist_th_m,
        c.class_name,
        c.num_gt,
        p.num_pred,
        p.num_tp
    from gt as c
    cross join thresholds as t
    inner join (
        select
            bin_lo_m, bin_hi_m, dist_th_m, class_name,
            count(*) as num_pred,
            count(*) filter (where is_tp) as num_tp
        from labelled
        group by bin_lo_m, bin_hi_m, dist_th_m, class_name
    ) as p
        on c.bin_lo_m = p.bin_lo_m and c.bin_hi_m = p.bin_hi_m
        and t.dist_th_m = p.dist_th_m and c.class_name = p.class_name
    where p.num_tp > 0
),

-- the 101-point interpolation of ap_from_detections.sql (see there), per curve
grid as (
    select
        c.*,
        g.i,
        case when g.i = 100 then 1.0::double else g.i::double * 0.01::double end as x
    from curves as c
    cross join range(101) as g (i)
),

located as (
    select
        *,
        case
            when least(c0 + 1, num_tp)::double / num_gt::double <= x then least(c0 + 1, num_tp)
            when least(c0, num_tp)::double / num_gt::double <= x then least(c0, num_tp)
            else greatest(c0 - 1, 0)
        end as c
    from (select *, floor(x * num_gt::double)::bigint as c0 from grid)
),

interpolated as (
    select
        l.bin_lo_m,
        l.bin_hi_m,
        l.dist_th_m,
        l.class_name,
        l.i,
        case
            when l.x > l.num_tp::double / l.num_gt::double then 0.0::double
            when l.c = l.num_tp then l.num_tp::double / l.num_pred::double
            when t.k = 1 then 1.0::double
            when l.c::double / l.num_gt::double = l.x then l.c::double / (t.k - 1)::double
            else ((l.c + 1)::double / t.k::double - l.c::double / (t.k - 1)::double)
                / ((l.c + 1)::double / l.num_gt::double - l.c::double / l.num_gt::double)
                * (l.x - l.c::double / l.num_gt::double)
                + l.c::double / (t.k - 1)::double
        end as precision
    from located as l
    left join true_positives as t
        on l.bin_lo_m = t.bin_lo_m and l.bin_hi_m = t.bin_hi_m and l.dist_th_m = t.dist_th_m
        and l.class_name = t.class_name and l.c + 1 = t.tp
),

curve_ap as (
    select
        i.bin_lo_m,
        i.bin_hi_m,
        i.dist_th_m,
        i.class_name,
        avg(greatest(i.precision - ev.min_precision, 0.0)) / (1.0 - ev.min_precision) as ap
    from interpolated as i
    cross join evaluation as ev
    where i.i >= round(100.0 * ev.min_recall) + 1
    group by i.bin_lo_m, i.bin_hi_m, i.dist_th_m, i.class_name, ev.min_precision
),

bin_classes as (
    select
        coalesce(g.bin_lo_m, p.bin_lo_m) as bin_lo_m,
        coalesce(g.bin_hi_m, p.bin_hi_m) as bin_hi_m,
        coalesce(g.class_name, p.class_name) as class_name,
        coalesce(g.num_gt, 0) as num_gt,
        coalesce(p.num_pred, 0) as num_pred
    from gt as g
    full outer join (
        select bin_lo_m, bin_hi_m, class_name, count(*) // 4 as num_pred
        from predictions
        group by bin_lo_m, bin_hi_m, class_name
    ) as p on g.bin_lo_m = p.bin_lo_m and g.bin_hi_m = p.bin_hi_m and g.class_name = p.class_name
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        c.bin_lo_m,
        c.bin_hi_m,
        c.class_name,
        c.num_gt,
        c.num_pred,
        -- mean over the four thresholds; a threshold without a TP contributes 0
        coalesce(sum(a.ap), 0.0) / 4.0 as ap
    from bin_classes as c
    left join curve_ap as a
        on c.bin_lo_m = a.bin_lo_m and c.bin_hi_m = a.bin_hi_m and c.class_name = a.class_name
    group by c.bin_lo_m, c.bin_hi_m, c.class_name, c.num_gt, c.num_pred
)

select * from final
order by bin_lo_m, bin_hi_m, class_name

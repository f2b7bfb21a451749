-- ap_from_detections: per-class AP at LCA 0 for one matching threshold, recomputed in SQL from
-- the per-box tables of one evaluation (eval_detections, eval_gt), exactly as
-- lt3d/metrics/curves.py (nuscenes-devkit 1.2.0) computes it:
--   predictions of the class in the devkit's processing order (score descending; among equal
--   scores the larger row first), cumulative TP / FP, precision = tp / (tp + fp),
--   recall = tp / num_gt; precision sampled at the 101 recall points i * 0.01 with np.interp
--   semantics (right = 0; at an exact hit the last prediction of that recall; linear in
--   between); ap = mean over the points i > round(100 * min_recall) of
--   max(precision - min_precision, 0), divided by (1 - min_precision). min_recall and
--   min_precision are the evaluation's own (nuscenes: 0.1 / 0.1; lt3d: 0 / 0). A class without
--   GT or without any TP has ap 0.
-- Returns one row per class with GT or predictions in the evaluation:
--   class_name, num_gt, num_pred, num_tp, ap.
-- Parameters: $evaluation_key (a folder of <store>/evaluations/), $dist_th_m (0.5, 1, 2 or 4).
with

evaluation as (
    select evaluation_key, min_recall, min_precision
    from evaluations
    where evaluation_key = $evaluation_key
),

gt as (
    select class_name, count(*) as num_gt
    from eval_gt
    where evaluation_key = $evaluation_key
    group by class_name
),

predictions as (
    select
        class_name,
        score,
        "row",
        case $dist_th_m
            when 0.5 then tp_0_5m
            when 1 then tp_1_0m
            when 2 then tp_2_0m
            when 4 then tp_4_0m
            else error('dist_th_m: expected 0.5, 1, 2 or 4')
        end as is_tp
    from eval_detections
    where evaluation_key = $evaluation_key
),

-- steps: ranks in processing order ---------------------------------------------------------
ranked as (
    select
        class_name,
        is_tp,
        row_number() over (partition by class_name order by score desc, "row" desc) as k
    from predictions
),

-- each TP: its rank k among the class's predictions and tp, its rank among the TPs
true_positives as (
    select class_name, k, row_number() over (partition by class_name order by k) as tp
    from ranked
    where is_tp
),

classes as (
    select
        coalesce(g.class_name, p.class_name) as class_name,
        coalesce(g.num_gt, 0) as num_gt,
        coalesce(p.num_pred, 0) as num_pred,
        coalesce(p.num_tp, 0) as num_tp
    from gt as g
    full outer join (
        select class_name, count(*) as num_pred, count(*) filter (where is_tp) as num_tp
        from predictions
        group by class_name
    ) as p on g.class_name = p.class_name
),

-- the 101 recall points x = i * 0.01 of each class with a TP
grid as (
    select
        cl.class_name,
        cl.num_gt,
        cl.num_pred,
        cl.num_tp,
        g.i,
        case when g.i = 100 then 1.0::double else g.i::double * 0.01::double end as x
    from classes as cl
    cross join range(101) as g (i)
    where cl.num_gt > 0 and cl.num_tp > 0
),

-- np.interp's j, the last prediction with recall <= x, has c = the largest count of TPs with
-- c / num_gt <= x (floor(x * num_gt), made exact by testing its neighbours in float64). For
-- c < num_tp it is the prediction just before the (c + 1)-th TP.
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
        l.class_name,
        l.i,
        case
            -- right of the last recall: right = 0
            when l.x > l.num_tp::double / l.num_gt::double then 0.0::double
            -- x is the last recall: the last prediction's precision
            when l.c = l.num_tp then l.num_tp::double / l.num_pred::double
            -- left of the first recall (the first prediction is a TP): its precision, 1
            when t.k = 1 then 1.0::double
            -- an exact hit: the last prediction with that recall, c TPs in k - 1 predictions
            when l.c::double / l.num_gt::double = l.x then l.c::double / (t.k - 1)::double
            -- linear between that prediction and the next one (the TP)
            else ((l.c + 1)::double / t.k::double - l.c::double / (t.k - 1)::double)
                / ((l.c + 1)::double / l.num_gt::double - l.c::double / l.num_gt::double)
                * (l.x - l.c::double / l.num_gt::double)
                + l.c::double / (t.k - 1)::double
        end as precision
    from located as l
    left join true_positives as t on l.class_name = t.class_name and l.c + 1 = t.tp
),

class_ap as (
    select
        i.class_name,
        avg(greatest(i.precision - ev.min_precision, 0.0))
        / (1.0 - ev.min_precision) as ap
    from interpolated as i
    cross join evaluation as ev
    where i.i >= round(100.0 * ev.min_recall) + 1
    group by i.class_name, ev.min_precision
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        cl.class_name,
        cl.num_gt,
        cl.num_pred,
        cl.num_tp,
        coalesce(a.ap, 0.0) as ap
    from classes as cl
    left join class_ap as a on cl.class_name = a.class_name
)

select * from final
order by class_name

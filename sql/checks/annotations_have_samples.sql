-- annotations_have_samples: annotations whose sample is not a sample of the same dataset.
-- Returns one row per offending annotation: dataset, annotation_token, sample_token,
-- class_nuscenes_lt3d. Empty means pass.
with

boxes as (
    select dataset, annotation_token, sample_token, class_nuscenes_lt3d
    from annotations
),

-- final ------------------------------------------------------------------------------------
final as (
    select b.*
    from boxes as b
    anti join samples as s on b.dataset = s.dataset and b.sample_token = s.sample_token
)

select * from final
order by dataset, annotation_token

-- scores_in_domain: detections whose score is not a finite number of its entry's score domain
-- (the manifest's score_domain: '[0, 1]', '[0, inf)' or 'real'; '[0, 1]' where the manifest
-- declares none), 3D and 2D entries. NaN, infinite and null scores are always offending.
-- Returns one row per offending detection: table_name, detector_key, sample_token,
-- sample_data_token (2D only), detection_index, class_name, score, score_domain, fix (the
-- command that repairs the entry). Empty means pass.
with

entries as (
    select
        detector_key, score_domain, method, import_format,
        'lt3d detections rm ' || detector_key as rm
    from detection_entries
),

boxes as (
    select
        'detections' as table_name, detector_key, sample_token,
        null::varchar as sample_data_token, detection_index, class_name, score
    from detections
    union all
    select
        'detections_2d' as table_name, detector_key, sample_token, sample_data_token,
        detection_index, class_name, score
    from detections_2d
),

-- steps ------------------------------------------------------------------------------------
scored as (
    select
        b.*,
        e.score_domain,
        case
            when e.import_format is not null
                then e.rm || ', then import the file again with its scores in '
                    || e.score_domain || ' or with the score domain they have declared'
            when e.method is not null
                then e.rm || ' (a re-run of lt3d fuse ' || e.method || ' fuses it again, '
                    || 'recording its score domain)'
            else e.rm || ' (a re-run of its detector computes it again)'
        end as fix,
        -- isfinite rejects NaN and infinities; a null score makes the whole test null
        isfinite(b.score) and case e.score_domain
            when '[0, 1]' then b.score >= 0 and b.score <= 1
            when '[0, inf)' then b.score >= 0
            when 'real' then true
            else false
        end as ok
    from boxes as b
    inner join entries as e on b.detector_key = e.detector_key
),

-- final ------------------------------------------------------------------------------------
final as (
    select
        table_name, detector_key, sample_token, sample_data_token, detection_index, class_name,
        score, score_domain, fix
    from scored
    where not coalesce(ok, false)
)

select * from final
order by table_name, detector_key, sample_token, sample_data_token, detection_index

"""The HLO accounting behind bench/profile_train.py, on hand-written HLO, and bench config specs."""

from bench.common import hlo_index

MODULE = '''HloModule m

%cond_known (p: (s32[], f32[4])) -> pred[] {
  %p = (s32[], f32[4]) parameter(0)
  ROOT %c = pred[] fusion(%p), kind=kLoop, calls=%f0
}

%body_known (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %p = (s32[], f32[4]) parameter(0)
  ROOT %k = (s32[], f32[4]) fusion(%p), kind=kLoop, calls=%f1
}

%cond_data (p: (s32[], f32[4])) -> pred[] {
  %p = (s32[], f32[4]) parameter(0)
  ROOT %c = pred[] fusion(%p), kind=kLoop, calls=%f2
}

%body_data (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %p = (s32[], f32[4]) parameter(0)
  %a = f32[4]{0} fusion(%p), kind=kLoop, calls=%f3
  %w = (s32[], f32[4]) while(%p), condition=%cond_known, body=%body_known, backend_config={"known_trip_count":{"n":"3"}}
  ROOT %b = (s32[], f32[4]) custom-call(%w, %a), custom_call_target="gemm"
}

ENTRY %main (x: (s32[], f32[4])) -> (s32[], f32[4]) {
  %x = (s32[], f32[4]) parameter(0)
  %input_add_reduce_fusion.8 = f32[4]{0} fusion(%x), kind=kInput, calls=%f4
  %w2 = (s32[], f32[4]) while(%x), condition=%cond_data, body=%body_data
  ROOT %out = (s32[], f32[4]) copy(%w2)
}
'''


def test_kernel_names():
    index = hlo_index(MODULE)
    # a GPU trace names the kernel of fusion instruction `x.8` as `x_8`
    assert index['input_add_reduce_fusion_8'] is index['input_add_reduce_fusion.8']


def test_train_config_specs():
    """bench --configs specs: each option sets its field, a spec without a fold option gets
    TrainConfig's default fold (not the previous spec's), and a bad spec is refused."""
    import pytest

    from bench.common import op_scope, train_config
    from mjx_gcrl.config import TrainConfig
    base = TrainConfig()
    a = train_config(base, 'bfloat16:8:foldout:xla')
    assert (a.dtype, a.seeds, a.fold_norm, a.frozen_kernel) == ('bfloat16', 8, 'output', 'xla')
    b = train_config(a, 'float32:2:unfold')
    assert (b.dtype, b.seeds, b.fold_norm, b.frozen_kernel) == ('float32', 2, 'none', TrainConfig.frozen_kernel)
    assert train_config(b, 'bfloat16:8').fold_norm == TrainConfig.fold_norm == 'weights'
    for bad in ('bfloat16:8:fold:foldout', 'bfloat16:8:fast', 'bfloat16:8:flat', 'bfloat16:8:compute'):
        with pytest.raises(SystemExit):
            train_config(base, bad)
    # jax 0.10 wraps the scanned update in closed_call, jax 0.11 in eval_jaxpr
    for wrapper in ('closed_call', 'eval_jaxpr'):
        assert op_scope(f'jit(_run_chunk)/vmap()/while/body/{wrapper}/transpose(jvp(GCActor))/MLP_0/add') == \
            'transpose(jvp(GCActor))'

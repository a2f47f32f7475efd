"""benchmarks.host_copy end to end on a tiny batch (every variant puts each item's rows where the
one batch array would have them), and its argument check."""
import numpy as np

from benchmarks import host_copy


def test_tiny_run_prints_every_variant(capsys):
  assert host_copy.main(["--items", "8", "--chunk", "3", "--rows", "2", "--calls", "3",
                         "--no-record"]) == 0
  out = capsys.readouterr().out
  for name in host_copy.VARIANTS:
    assert f"{name}: " in out and "writers' gather" in out


def test_every_variant_holds_the_items_in_order():
  items, order = 7, np.asarray([4, 0, 6, 2, 1, 5, 3])
  held = None
  for name in host_copy.VARIANTS:
    for _ in range(2):  # "reused" fills the first call's arrays again
      _, held = host_copy.one_call(name, items, 3, order, held if name == "reused" else None)
    seg, rgb = (np.asarray(x) for x in held)
    assert seg.shape == (items, 2, 128, 256) and rgb.shape == (items, 2, 128, 256, 3)
    np.testing.assert_array_equal(seg[:, 0, 0, 0], np.arange(items), err_msg=name)
    np.testing.assert_array_equal(rgb[:, 1, 5, 9, 2], 3 * np.arange(items), err_msg=name)


def test_bad_arguments_are_an_error(capsys):
  assert host_copy.main(["--calls", "1", "--no-record"]) == 2
  assert "--calls >= 2" in capsys.readouterr().err

"""Named blocks (twin.controllers.layout), and the ip and lqp problems laid out with them."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from twin.controllers.layout import Layout, SparsePattern
from twin.grid import load_case


def test_blocks_follow_one_another():
    lay = Layout(("va", 3), ("vm", 3), ("p", 2), ("z", 1))
    assert lay.size == 9
    assert (lay.vm.start, lay.vm.stop, lay.vm.slice) == (3, 6, slice(3, 6))
    assert lay["p"] is lay.p and "z" in lay and "q" not in lay
    np.testing.assert_array_equal(lay.p.at([0, 1]), [6, 7])
    assert lay.span("vm", "z") == slice(3, 9)
    assert [b.name for b in lay.extend(("lines", 4))] == ["va", "vm", "p", "z", "lines"]
    np.testing.assert_array_equal(lay.pack(p=[1, 2], z=[3]), [1.0, 2.0, 3.0])
    assert "vm  [3:6]  3" in lay.describe()


@pytest.mark.parametrize("blocks, match", [
    ((("a", 1), ("a", 2)), "taken"), ((("size", 1),), "taken"), ((("span", 1),), "taken"),
    ((("a", -1),), "size -1")])
def test_bad_blocks_are_named(blocks, match):
    with pytest.raises(ValueError, match=match):
        Layout(*blocks)


def test_pack_checks_sizes_and_order():
    lay = Layout(("a", 2), ("b", 1), ("c", 1))
    with pytest.raises(ValueError, match="'b' has 1 entries, got 2"):
        lay.pack(a=[0, 0], b=[1, 2])
    with pytest.raises(ValueError, match="do not follow one another"):
        lay.pack(a=[0, 0], c=[1])
    with pytest.raises(ValueError, match="unknown blocks"):
        lay.pack(d=[1])


def test_sparse_pattern_names_its_value_blocks():
    pat = SparsePattern()
    pat.add("diag", np.arange(3), np.arange(3))
    pat.add("corner", 0, [1, 2])                      # a scalar row repeated
    assert pat.layout.corner.slice == slice(3, 5)
    np.testing.assert_array_equal(pat.rows, [0, 1, 2, 0, 0])
    np.testing.assert_array_equal(pat.cols, [0, 1, 2, 1, 2])


@pytest.mark.parametrize("elastic", [False, True], ids=["ipopt", "elastic"])
def test_ip_layout_covers_its_vectors(elastic):
    """The ip structure's blocks tile the decision vector, the rows and the nonzeros."""
    from twin.controllers.ip.structure import Structure
    from twin.hour import HourModel
    net = load_case("ieee33")
    s = Structure(net, HourModel(net), 32, elastic=elastic)
    assert s.var.size == 2 * s.ns.size + net.n_gen + s.gbus.size + s.ren.size + 1 + (
        s.ns.size + s.br.size + s.inv.size + s.gbus.size if elastic else 0)
    assert s.jac.size == s.jac_rows.size == s.jac_cols.size
    assert s.jac_rows.max() < s.con.size and s.jac_cols.max() < s.var.size
    assert s.hess.size == s.h_inv.size
    assert np.all(s.hess_rows >= s.hess_cols) and s.hess_rows.max() < s.var.size


@pytest.mark.skipif(importlib.util.find_spec("highspy") is None,
                    reason="highspy is not installed")
def test_lqp_layout_is_the_matrix_shape():
    from twin.controllers.lqp import LinDistFlowController
    ctrl = LinDistFlowController(load_case("ieee33"))
    prog = ctrl.programme
    assert ctrl.a_matrix.shape == (prog.row.size, prog.col.size)
    assert prog.hour_cols[0] == prog.col.pg.start and prog.hour_cols[-1] == prog.col.s_hi.stop - 1
    assert prog.hour_rows[-1] == prog.row.br.stop - 1

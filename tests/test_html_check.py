"""apr_small.booktools.html_check finds TeX that escaped the maths in built HTML (tiny fixtures)."""

import pytest

from apr_small.booktools.html_check import check_tree, find_tex_leaks, main

# What Sphinx wrote for chapter 5's proof before the fix: a line of inline maths that
# began with "+ \tfrac" became a list item.
LEAKED = """<section class="tex2jax_ignore mathjax_ignore" id="proof">
<p>Expanding, $\\lVert A + t n^\\top / x\\rVert_F^2 = \\lVert A\\rVert_F^2</p>
<ul class="simple">
<li><p>\\tfrac{2}{x} \\operatorname{tr}(A^\\top t n^\\top)</p></li>
</ul>
</section>"""

CLEAN = """<section class="tex2jax_ignore mathjax_ignore" id="ok">
<p>The loss is <span class="math notranslate nohighlight">\\(\\frac{1}{2} r^2\\)</span>, see below.</p>
<div class="math notranslate nohighlight">\\[\\operatorname{tr}(A) = \\sum_i a_{ii}\\]</div>
<ul><li><p>Code: <code class="docutils literal"><span class="pre">\\frac</span></code> is a command.</p></li></ul>
<div class="cell_output"><pre>\\tfrac printed by a cell</pre></div>
<p>A price of 5 $ and a path C:\\Users are fine.</p>
</section>"""


def test_list_item_and_paragraph_with_tex_are_reported():
    leaks = find_tex_leaks(LEAKED, "05.html")
    assert [(x.tag, x.line) for x in leaks] == [("p", 2), ("p", 4)]
    assert leaks[1].text.startswith("\\tfrac{2}{x}")
    assert "05.html:4: <p> shows TeX outside maths" in str(leaks[1])


def test_maths_code_and_outputs_are_not_checked():
    assert find_tex_leaks(CLEAN) == []


def test_a_leading_command_is_reported_even_if_unlisted():
    assert [x.text for x in find_tex_leaks("<ul><li>\\varepsilon is small</li></ul>")] == ["\\varepsilon is small"]


def test_check_tree_and_the_command_line(tmp_path, capsys):
    (tmp_path / "good.html").write_text(CLEAN)
    assert check_tree(tmp_path) == (1, [])
    assert main([str(tmp_path)]) == 0
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "bad.html").write_text(LEAKED)
    n, leaks = check_tree(tmp_path)
    assert n == 2 and {x.path for x in leaks} == {"sub/bad.html"}
    assert main([str(tmp_path)]) == 1
    out = capsys.readouterr()
    assert "sub/bad.html:4" in out.out and "list item" in out.err


def test_missing_or_empty_folder_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no folder"):
        check_tree(tmp_path / "nope")
    with pytest.raises(ValueError, match="no .html page"):
        check_tree(tmp_path)

"""`coff extract-pixel-features` options that are checked before any work starts."""

from __future__ import annotations

import argparse

from coff.cli.extract_pixel_features import add_parser


def _args(tmp_path, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["extract-pixel-features", "--fragments", str(tmp_path), "--frames", str(tmp_path),
                              "--out", str(tmp_path / "out"), *extra])


def test_the_single_view_quirk_switch_belongs_to_the_random_selector(tmp_path, capsys):
    args = _args(tmp_path, "--selector", "complement", "--no-single-view-quirk")
    assert args.func(args) == 2
    assert "--no-single-view-quirk is an option of the random selector, not of 'complement'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()

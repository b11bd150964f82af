"""``python -m data_recipes {list,show,fetch}``: the recipes from the command line.

``fetch NAME`` prints one ``filename<TAB>path`` line per resolved file on stdout; errors are a
single line on stderr and exit status 1. ``fetch 300w [--from DIR]`` (a folder recipe, see
:mod:`data_recipes.ibug300w`) verifies every file and prints ``300w<TAB>folder``.
"""

from __future__ import annotations

import argparse
import sys

from . import ibug300w
from .recipe import (RecipeError, _cache_dir, _mirror_dir, fetch, list_recipes, load_recipe,
                     resolve)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m data_recipes",
                                description="Fetch and verify the data files of a recipe.")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the recipes")
    show = sub.add_parser("show", help="show a recipe's files, checksums and sources")
    show.add_argument("name")
    f = sub.add_parser("fetch", help="find (mirror, cache) or download a recipe's files")
    f.add_argument("name", nargs="+", help="recipe name(s), see `list`")
    f.add_argument("--dest", help="also copy the verified files into this directory")
    f.add_argument("--mirror", help="data mirror root (default $MMSTN_DATA_MIRROR or "
                                    "../shared/data); '' for none")
    f.add_argument("--cache", help="cache root (default $MMSTN_CACHE or ~/.cache/mmstn)")
    f.add_argument("--file", action="append", dest="files", metavar="FILENAME",
                   help="only this file of the recipe (repeatable)")
    f.add_argument("--no-progress", action="store_true", help="no download progress bars")
    f.add_argument("--from", dest="from_dir", metavar="DIR",
                   help="300w only: prepare the crops from your copy of the official 300-W "
                        "release in DIR (see docs/data.md)")
    f.add_argument("-v", "--verbose", action="store_true",
                   help="also say where each file came from (mirror, cache, download)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "list":
            for name in list_recipes():
                r = load_recipe(name)
                print(f"{name}\t{r.title}")
            return 0
        if args.command == "show":
            r = load_recipe(args.name)
            print(f"{r.name}: {r.title}")
            print(f"  provides: {r.provides}")
            print(f"  licence:  {r.licence}")
            print(f"  mirror:   {_mirror_dir(r, None) or '(none)'}")
            print(f"  cache:    {_cache_dir(r, None)}")
            for f in r.files:
                src = f.url or (f"{r.archives[f.archive].url} ! {f.member}" if f.archive
                                else f"manual: {f.manual}")
                print(f"  - {f.name}{' (optional)' if f.optional else ''}")
                print(f"      sha256: {f.sha256 or '(unknown: structural check by the reader)'}")
                print(f"      from:   {src}")
            return 0
        mirror = False if args.mirror == "" else args.mirror
        if args.from_dir is not None and args.name != [ibug300w.NAME]:
            raise RecipeError(f"--from is for the {ibug300w.NAME} recipe only")
        for name in args.name:
            if name == ibug300w.NAME:  # a folder recipe: every file verified by its module
                if args.dest or args.files:
                    raise RecipeError(f"{name}: --dest and --file do not apply to a folder recipe")
                path = ibug300w.fetch_300w(mirror=mirror, cache=args.cache,
                                           from_dir=args.from_dir, progress=not args.no_progress)
                print(f"{name}\t{path}")
                continue
            if args.verbose:
                r = load_recipe(name)
                selected = r.files if not args.files else [r.file(n) for n in args.files]
                for f in selected:
                    path, origin = resolve(r, f, mirror=mirror, cache=args.cache,
                                           progress=not args.no_progress)
                    print(f"{f.name}\t{path}\t{origin}", file=sys.stderr)
            paths = fetch(name, args.dest, mirror=mirror, cache=args.cache,
                          progress=not args.no_progress, files=args.files)
            for fname, path in paths.items():
                print(f"{fname}\t{path}")
        return 0
    except RecipeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""``mrslam vocab train`` and ``mrslam vocab info``."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mrslam.cli._common import add_dataset_args, open_dataset
from mrslam.errors import DatasetError


def add(sub, common) -> None:
    vc = sub.add_parser("vocab", help="train and inspect vocabulary trees")
    vsub = vc.add_subparsers(dest="vocab_command", required=True)
    vt = vsub.add_parser("train", parents=[common], help="train a vocabulary (hierarchical k-medians)")
    vt.add_argument("--images", nargs="+", metavar="GLOB", help="training images (globs)")
    add_dataset_args(vt)
    vt.add_argument("--frames", metavar="a:b", help="frame range of the sequence")
    vt.add_argument("--every", type=int, default=5, help="use every N-th frame of a sequence (default 5)")
    vt.add_argument("--k", type=int, default=10, help="branching factor (default 10)")
    vt.add_argument("--L", type=int, default=6, help="depth (default 6)")
    vt.add_argument("--features", type=int, default=1000, help="ORB features per image (default 1000)")
    vt.add_argument("--seed", type=int, default=0)
    vt.add_argument("--json", action="store_true")
    vt.add_argument("--out", required=True, help="output vocabulary (.npz)")
    vt.set_defaults(func=train)
    vi = vsub.add_parser("info", help="k, L, words and format of a vocabulary")
    vi.add_argument("vocabulary", help="vocabulary file: .npz, DBoW2/DBoW3 .yml[.gz], ORBvoc.txt")
    vi.add_argument("--json", action="store_true")
    vi.set_defaults(func=info)


def train(args: argparse.Namespace) -> int:
    import glob

    from mrslam import vocab
    from mrslam.io import parse_frame_range
    from mrslam.io.atomic import write_json_atomic
    from mrslam.progress import progress

    images: list = []
    if args.images:
        for pattern in args.images:
            hits = sorted(glob.glob(pattern)) or ([pattern] if Path(pattern).is_file() else [])
            if not hits:
                raise DatasetError(f"{pattern}: no image matches")
            images.extend(Path(h) for h in hits)
    if args.kitti or args.euroc or args.bag:
        from mrslam.config import load_config

        seq = open_dataset(args, load_config(args.config, args.set) if args.bag else None)
        a, b = parse_frame_range(args.frames, int(seq.frame_ids[-1]) + 1)
        ids = seq.ids_in(a, b)[:: args.every]
        images.extend((seq, int(i)) for i in ids)
    if not images:
        raise DatasetError("vocab train: give --images GLOB... or --kitti ROOT --sequence SEQ (or --euroc DIR)")
    descs = vocab.descriptors_of(images, args.features, progress)
    t0 = time.perf_counter()
    voc = vocab.train(descs, args.k, args.L, args.seed)
    dt = time.perf_counter() - t0
    voc.save(args.out)
    info = {**voc.info(), "images": len(descs), "descriptors": int(sum(len(d) for d in descs)),
            "train_s": round(dt, 2), "path": str(args.out)}
    write_json_atomic(str(args.out) + ".json", info)
    print(json.dumps(info) if args.json else
          f"{args.out}: k={voc.k} L={voc.L} words={voc.n_words} from {info['descriptors']} descriptors "
          f"of {len(descs)} images in {dt:.1f} s")
    return 0


def info(args: argparse.Namespace) -> int:
    from place_recognition.vocabulary import VocabularyTree

    t0 = time.perf_counter()
    voc = VocabularyTree.load(args.vocabulary)
    info = {**voc.info(), "load_s": round(time.perf_counter() - t0, 4), "path": str(args.vocabulary)}
    if args.json:
        print(json.dumps(info))
    else:
        print(f"{args.vocabulary}: format {info['format']}, k={info['k']}, L={info['L']}, "
              f"{info['words']} words, {info['nodes']} nodes (loaded in {info['load_s']:.3f} s)")
    return 0

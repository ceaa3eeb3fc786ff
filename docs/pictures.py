#!/usr/bin/env python3
"""The README's pictures, made from a run folder: docs/report.png (headless Chromium's
screenshot of its report.html) and docs/plan.png (`kinect-slam plan` on its map).

Usage: python docs/pictures.py RUN_FOLDER --start X,Y --goal X,Y
(the README's: a `kinect-slam run` of ../shared/data/rgbd_dataset_freiburg3_teddy_0-149,
--start 0.3,-0.6 --goal 3.0,-2.2).
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

DOCS = Path(__file__).resolve().parent
WIDTH_PX = 760  # what the README shows; the pictures stay small in the repository


def shrink(path: Path, width: int = WIDTH_PX, height: int | None = None) -> None:
    """Resize to `width` (area filter), cut to `height`, write as an 8-colour-bit PNG."""
    image = cv2.imread(str(path))
    scale = width / image.shape[1]
    image = cv2.resize(image, (width, round(image.shape[0] * scale)),
                       interpolation=cv2.INTER_AREA)
    if height is not None:
        image = image[:height]
    cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('run', type=Path)
    parser.add_argument('--start', required=True)
    parser.add_argument('--goal', required=True)
    args = parser.parse_args()
    chromium = shutil.which('chromium') or sys.exit('chromium is not installed')
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([chromium, '--headless', '--no-sandbox', '--disable-gpu',
                        '--disable-quic', '--no-first-run', '--disable-background-networking',
                        '--disable-component-update', '--disable-sync', '--hide-scrollbars',
                        f'--user-data-dir={profile}', '--window-size=1040,1500',
                        f'--screenshot={DOCS / "report.png"}',
                        (args.run / 'report.html').resolve().as_uri()],
                       check=True, capture_output=True)
    shrink(DOCS / 'report.png', height=1000)
    subprocess.run([sys.executable, '-m', 'kinect_slam', 'plan', str(args.run), '--start',
                    args.start, '--goal', args.goal, '--png', str(DOCS / 'plan.png'), '-q'],
                   check=True, stdout=subprocess.DEVNULL)
    shrink(DOCS / 'plan.png', width=560)
    for name in ('report.png', 'plan.png'):
        print(f'{DOCS / name}: {(DOCS / name).stat().st_size // 1024} kB')


if __name__ == '__main__':
    main()

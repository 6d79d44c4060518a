"""The prior's drawn size against the truth's, by guidance scale (docs/results.md, section 12).

For each catalogue prompt: the ground truth's mean object area over the training box
(``classifier.ground_truth_area``, 32 renders per view word) and the mean area of 32 DDIM
samples (8 per view word, 30 steps, seed 0; ``size_hold.prior_area``) at each scale. Prints a
markdown table. About 7 minutes at one thread.

    OMP_NUM_THREADS=1 python docs/scripts/guidance_area.py
"""

from __future__ import annotations

import torch

from warpnerf import size_hold
from warpnerf.catalogue import VIEW_WORDS, load_catalogue
from warpnerf.prior.classifier import ground_truth_area
from warpnerf.prior.interface import load_prior

SCALES = (7.5, 5.0, 2.0, 1.0)


def main() -> None:
    torch.set_num_threads(1)
    prior, catalogue = load_prior(), load_catalogue()
    print("| prompt | truth's area | " + " | ".join(f"guidance {g:g}" for g in SCALES) + " |")
    print("|---" * (2 + len(SCALES)) + "|")
    for scene in catalogue.scenes:
        truth = sum(ground_truth_area(scene, v) for v in VIEW_WORDS) / len(VIEW_WORDS)
        cells = []
        for g in SCALES:
            area = size_hold.prior_area(prior, scene.prompt, 8, 30, seed=0, guidance=g)
            cells.append(f"{area:.3f} ({area / truth:.2f}x)")
        print(f"| {scene.prompt} | {truth:.3f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

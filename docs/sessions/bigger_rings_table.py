"""The tables of docs/sessions/bigger_rings.sh's results (its $OUT folder), as markdown.

python3 docs/sessions/bigger_rings_table.py docs/results/bigger-rings-2026-12-25
"""

import json
import sys
from pathlib import Path

DEADLINES_S = (10, 9, 8, 7, 6, 5)


def rows(path: Path) -> dict:
    """{friction label (and "all"): figures} of a truss-eval --governor JSON."""
    return json.loads(path.read_text())["results"]


def main(out: Path) -> None:
    sizes = sorted({int(p.name.split("-")[1][1:]) for p in out.glob("governor-m*-population.json")})
    print("| sections | ok % | worst v rad/s | first - last latch s | peak T N | energy J per ring | CPU s |")
    print("|---:|---:|---:|---|---:|---:|---:|")
    for n in sizes:
        a = rows(out / f"governor-m{n}-population.json")["all"]
        cpu = (out / f"governor-m{n}-population.time").read_text().split()[0]
        print(
            f"| {n} | {100 * a['success_share']:.1f} | {a['worst_latch_velocity_rad_s']:.3f} | "
            f"{a['first_latch_s']:.2f} - {a['last_latch_s']:.2f} | {a['peak_tension_n']:.3f} | "
            f"{a['mean_motor_work_j']:.3f} | {cpu} |"
        )
    print()
    print("Shortest deployment time t_d [s] at which every ring of a friction meets the criterion")
    print("(within t_d +- 0.5 s at <= 0.1 rad/s), of those tried:")
    print()
    print("| sections | 0.0005 N m s | 0.001 N m s | 0.0015 N m s |")
    print("|---:|---:|---:|---:|")
    for n in sizes:
        best = {}
        for td in DEADLINES_S:
            path = out / (f"governor-m{n}-population.json" if td == 10 else f"governor-m{n}-td{td}.json")
            if not path.is_file():
                continue
            for label, figures in rows(path).items():
                if label != "all" and figures["success_share"] == 1.0:
                    best[label] = min(best.get(label, td), td)
        cells = [f"{best[c]}" if c in best else "> 10" for c in ("0.0005", "0.001", "0.0015")]
        print(f"| {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))

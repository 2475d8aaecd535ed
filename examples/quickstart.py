"""End to end on the embedded defaults, offline, with LeRobot's own CLIs: the Kitchen, the embedded tiny MLLM,
OCI with feature reuse.

    .venv/bin/python examples/quickstart.py [--out outputs/quickstart] [--steps 600] [--demos 10]

1. `lerobot-oci record-kitchen` writes scripted-expert demonstrations of two Kitchen tasks (left view) as a
   LeRobot dataset.
2. `lerobot-train --policy.type=oci`, whose defaults are the method: the `tiny` MLLM (shipped in the package)
   rewrites each episode's instruction from its first frame once, stored with the dataset, and its embedding
   feeds the Feature Reuse Mechanism.
3. `lerobot-eval --env.type=kitchen` runs the checkpoint; the MLLM is asked once per episode, and each
   augmented instruction is logged.
4. `lerobot-oci show` draws the first frame of episode 0 with the tiny model's boxes and directions.

It prints the success rate per task (a short run: a few minutes on 2 CPU cores, so expect a policy far from
the benchmark's) and where the checkpoint and the picture are.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
TASKS = "light_switch,slide_cabinet"
VIEW = "left"


def run(command: list[str], log: Path | None = None) -> str:
    """Run one CLI of the venv, echoing it and streaming its output as it comes (lerobot-train's loss lines,
    lerobot-eval's progress bar); its combined output, also kept in `log`."""
    print("$", " ".join(command), flush=True)
    process = subprocess.Popen([str(BIN / command[0]), *command[1:]], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    chunks = []
    # Chunks, not lines: a progress bar redraws its line with carriage returns and would show only at its end.
    for chunk in iter(lambda: process.stdout.read1(4096), b""):
        sys.stdout.buffer.write(chunk)
        sys.stdout.flush()
        chunks.append(chunk)
    process.wait()
    output = b"".join(chunks).decode(errors="replace")
    if log is not None:
        log.write_text(output)
    if process.returncode != 0:
        sys.exit(f"{command[0]} failed (exit status {process.returncode}); its output is above")
    return output


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"))
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--demos", type=int, default=10, help="demonstrations per task")
    parser.add_argument("--episodes", type=int, default=5, help="evaluation episodes per task")
    args = parser.parse_args()
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    demos, train, evaluation = args.out / "demos", args.out / "train", args.out / "eval"

    run(["lerobot-oci", "record-kitchen", "--tasks", TASKS, "--episodes-per-task", str(args.demos),
         "--camera-views", VIEW, "--images", "--root", str(demos)])  # fmt: skip
    run([
        "lerobot-train", "--dataset.repo_id=local/kitchen_quickstart", f"--dataset.root={demos}",
        "--policy.type=oci", "--policy.push_to_hub=false", "--policy.device=cpu",
        "--policy.cache_image_features=true", f"--steps={args.steps}", "--batch_size=64",
        f"--save_freq={args.steps}", f"--log_freq={max(1, args.steps // 12)}",
        "--num_workers=1", f"--output_dir={train}", "--wandb.enable=false",
    ], args.out / "train.log")  # fmt: skip
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    log = run([
        "lerobot-eval", f"--policy.path={checkpoint}", "--policy.device=cpu", "--env.type=kitchen",
        f"--env.task={TASKS}", "--env.split_tasks=true", f"--env.camera_views={VIEW}",
        f"--eval.n_episodes={args.episodes}", "--eval.batch_size=5", "--eval.use_async_envs=false",
        f"--output_dir={evaluation}",
    ], args.out / "eval.log")  # fmt: skip
    picture = args.out / "first_frame.png"
    run(["lerobot-oci", "show", f"--dataset.root={demos}", "--episode=0", "--mllm.backend=tiny", f"--out={picture}"])

    print("\nWhat the tiny MLLM told the policy (one line per evaluation episode):")
    for line in re.findall(r"OCI augment: (episode .*)", log):
        print("  ", line)
    info = json.loads((evaluation / "eval_info.json").read_text())
    for entry in info["per_task"]:
        successes = entry["metrics"]["successes"]
        print(f"{entry['task_group']}: {sum(successes)}/{len(successes)} episodes succeeded")
    print(f"checkpoint: {checkpoint}\npicture: {picture}")


if __name__ == "__main__":
    main()

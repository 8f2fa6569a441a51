"""Where an update's time goes: torch.profiler tables of the real update code.

    python benchmark/profile_update.py            # scaleac_state at Hopper sizes (T_theta = 20), then pixels

Prints the operators by self CPU time for 40 critic updates of scaleac_state.py (Hopper sizes, N = 10,
T_theta = 20), then for two updates of scaleac_pixel.py and of the plain DrQ-v2 reference of
update_speed.py. All of it runs under the scripts' CPU allocator settings (keep_freed_cpu_memory and
updates_on_the_heap, what their train() does on CPU), the plain reference too: the tables compare
operators, not allocators.
Run by hand, like the other benchmarks.
"""
import os
import sys

import torch
from torch.profiler import profile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import update_speed  # noqa: E402


def table(fn, n, rows=12):
    # both sides under the scripts' allocator settings (scaleac_pixel's loop runs its updates on the heap)
    with update_speed.scaleac_pixel.updates_on_the_heap(torch.device("cpu")):
        fn(n)  # warm-up
        with profile() as prof:
            fn(n)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main():
    torch.set_num_threads(2)
    torch.manual_seed(0)
    update_speed.scaleac_state.keep_freed_cpu_memory()
    run, block = update_speed.make_scaleac(11, 3, 20)
    print(f"scaleac_state Hopper (11, 3), T_theta = 20: {2 * block} critic updates")
    print(table(run, 2 * block, rows=16))
    pixel_run = update_speed.make_pixel()[0]
    print("scaleac_pixel N = 10, batch 256: 2 updates")
    print(table(pixel_run, 2))
    print("plain DrQ-v2 with 10 heads, batch 256: 2 updates")
    print(table(update_speed.make_plain_pixel(), 2))


if __name__ == "__main__":
    main()

"""`python -m winch_emulator settle L1 L2 L3 L4 [--json]`, `... modes X Y Z [--json]`,
`... plant-bench [--rate HZ]... [--json]` or `python -m winch_emulator --interface IF --channel CH`."""

import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "settle":
        from winch_emulator.settle_cli import main as settle_main

        return settle_main(argv[1:])
    if argv and argv[0] == "modes":
        from winch_emulator.modes_cli import main as modes_main

        return modes_main(argv[1:])
    if argv and argv[0] == "plant-bench":
        from winch_emulator.plant_bench import main as bench_main

        return bench_main(argv[1:])
    from winch_emulator.run_cli import main as run_main

    return run_main(argv)


if __name__ == "__main__":
    sys.exit(main())

"""Schedules the paper's comparison on a server and prints its tables: run
`torqued serve --data-dir ./torqued-data` first, then
`python3 examples/compare_controllers.py [ADDRESS] [DURATION_S]`."""

import sys

import torqued

address = sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1:50051"
duration_s = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
with torqued.Client(address) as client:
    spec = torqued.experiment_spec("DFONTSM-STA vs FONTSM-STA vs FONTSM", gains="paper-sim",
                                   duration_s=duration_s)
    e = client.submit_experiment(spec)
    print(f"submitted {e.id}: {e.runs_total} runs")
    client.wait_experiment(e.id, progress=lambda x: print(f"  {x.progress_percent:5.1f} %"))
    results = client.experiment_results(e.id)
    for table in results.tables:
        print(f"\n{table.title}")
        print(" " * 12 + "".join(f"{c:>14}" for c in table.columns))
        for row in table.rows:
            print(f"{row.name:<12}" + "".join(f"{cell:>14}" for cell in row.cells))

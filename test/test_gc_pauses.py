"""ros.gc_pauses: the start-up heap frozen out of every collection, and the pauses counted."""
import gc

from lepex_ros.ros import gc_pauses


def test_freeze_heap_moves_startup_objects_out_of_collections():
    keep = [[i] for i in range(20000)]          # start-up objects: tracked containers
    try:
        frozen = gc_pauses.freeze_heap()
        assert frozen >= len(keep) and gc.get_freeze_count() == frozen
        # a full collection now walks only what is not frozen: far fewer objects than were there
        assert len(gc.get_objects()) < frozen
        mon = gc_pauses.monitor()
        again = gc_pauses.freeze_heap()
        assert mon is not None and again >= frozen and gc_pauses.monitor() is mon   # idempotent
        # the diagnostics report the count taken at the freeze (counting walks the frozen list under the GIL)
        assert mon.values()["gc_frozen_objects"] == str(again)
    finally:
        gc.unfreeze()


def test_monitor_counts_collections_per_generation_and_keeps_the_longest_pause():
    mon = gc_pauses.GcMonitor()
    gc.callbacks.append(mon)
    try:
        gc.collect(0)
        gc.collect(2)
    finally:
        gc.callbacks.remove(mon)
    assert mon.collections[0] >= 1 and mon.collections[2] >= 1
    assert mon.pause_max_ms > 0.0
    values = mon.values()
    assert values["gc_collections"].count("/") == 2 and abs(float(values["gc_pause_max_ms"]) - mon.pause_max_ms) <= 5e-4
    assert float(values["gc_pause_window_max_ms"]) > 0.0
    assert mon.window_max_ms() == 0.0            # the window restarts at each read

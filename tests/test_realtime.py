import gc

from cbfmix.realtime import freeze_heap


def test_freeze_heap_moves_the_live_heap_out_of_later_collections():
    try:
        n = freeze_heap()
        assert n > 1000 and gc.get_freeze_count() == n
        before = len(gc.get_objects(generation=2))
        assert before < n, "the frozen objects are no longer in the oldest generation"
    finally:
        gc.unfreeze()

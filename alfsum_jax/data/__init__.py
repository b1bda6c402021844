"""ALFRED data: episodes -> text views and frame features -> shards -> grain batches."""

# torchrl MultiSyncCollector: one worker process per env copy (resume is then not bit-exact)
name: multi_sync

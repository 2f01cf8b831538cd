// torchhand's tensor cache: a CPU allocator for PyTorch that keeps freed blocks by exact size and hands
// them out again, for processes on glibc's malloc.
//
// Why: the compiled optimizer's wrapper allocates ~100 buffers per ICP step anew (~20,000 per frame) and
// c10's default CPU allocator takes each from posix_memalign, which glibc serves outside its thread cache,
// on the slow path.  The same sizes recur every step, so a free list per size serves all but the first
// frame's (0.2% misses); benchmarks/bench_allocator.py measures it against c10's allocator and tcmalloc.
// It holds ~2 MB while tracking.  Built and loaded by torchhand/allocator.py; needs only c10's headers.
//
// Layout: every block starts with a 64-byte header holding its size, so the data stays 64-byte aligned
// (c10's alignment) and the data pointer is also the deleter's context (raw_deleter, is_simple_data_ptr).
#include <c10/core/Allocator.h>
#include <c10/core/CPUAllocator.h>
#include <c10/core/impl/alloc_cpu.h>

#include <pthread.h>

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <mutex>
#include <thread>
#include <unordered_map>
#include <vector>

namespace {

constexpr std::size_t kHeader = 64;

struct Cache {
  std::mutex mu;
  std::unordered_map<std::size_t, std::vector<void*>> free_blocks;
  std::size_t cached = 0, peak = 0;
  std::size_t limit = 0, max_block = 0;
  std::int64_t hits = 0, misses = 0;
};

// Never destroyed: tensors freed during interpreter shutdown still call release().
Cache& cache() {
  static Cache* c = new Cache();
  return *c;
}

void release(void* data) {
  if (data == nullptr) return;
  char* base = static_cast<char*>(data) - kHeader;
  const std::size_t n = *reinterpret_cast<std::size_t*>(base);
  Cache& c = cache();
  {
    std::lock_guard<std::mutex> guard(c.mu);
    if (n <= c.max_block && c.cached + n <= c.limit) {
      c.free_blocks[n].push_back(base);
      c.cached += n;
      if (c.cached > c.peak) c.peak = c.cached;
      return;
    }
  }
  c10::free_cpu(base);
}

struct TensorCache final : c10::Allocator {
  c10::DataPtr allocate(std::size_t n) override {
    const c10::Device cpu(c10::DeviceType::CPU);
    if (n == 0) return {nullptr, nullptr, &release, cpu};
    Cache& c = cache();
    void* base = nullptr;
    {
      std::lock_guard<std::mutex> guard(c.mu);
      auto it = c.free_blocks.find(n);
      if (it != c.free_blocks.end() && !it->second.empty()) {
        base = it->second.back();
        it->second.pop_back();
        c.cached -= n;
        ++c.hits;
      } else {
        ++c.misses;
      }
    }
    if (base == nullptr) {
      base = c10::alloc_cpu(n + kHeader);
      *reinterpret_cast<std::size_t*>(base) = n;
    }
    void* data = static_cast<char*>(base) + kHeader;
    return {data, data, &release, cpu};
  }
  c10::DeleterFnPtr raw_deleter() const override { return &release; }
  void copy_data(void* dest, const void* src, std::size_t count) const override {
    default_copy_data(dest, src, count);
  }
};

TensorCache* the_allocator() {
  static TensorCache* a = new TensorCache();
  return a;
}

// A fork while another thread holds the cache's lock would leave the child's copy locked forever: fork
// waits for the lock, and both sides release it.
void before_fork() { cache().mu.lock(); }
void after_fork() { cache().mu.unlock(); }

}  // namespace

// Priority 1 outranks c10's default (0); uninstall hands the place back at the same priority.
extern "C" {
void torchhand_tensor_cache_install(std::size_t limit, std::size_t max_block) {
  static const int at_fork = pthread_atfork(&before_fork, &after_fork, &after_fork);
  (void)at_fork;
  {
    std::lock_guard<std::mutex> guard(cache().mu);
    cache().limit = limit;
    cache().max_block = max_block;
  }
  c10::SetCPUAllocator(the_allocator(), 1);
}

void torchhand_tensor_cache_uninstall() { c10::SetCPUAllocator(c10::GetDefaultCPUAllocator(), 1); }

int torchhand_tensor_cache_installed() { return c10::GetCPUAllocator() == the_allocator(); }

// Frees every cached block (blocks in use come back to the cache, or to the system, when freed).
void torchhand_tensor_cache_empty() {
  std::vector<void*> blocks;
  {
    std::lock_guard<std::mutex> guard(cache().mu);
    for (auto& kv : cache().free_blocks) blocks.insert(blocks.end(), kv.second.begin(), kv.second.end());
    cache().free_blocks.clear();
    cache().cached = 0;
  }
  for (void* b : blocks) c10::free_cpu(b);
}

// For the tests: hold the cache's lock for a while, as an allocating thread does for a moment.
void torchhand_tensor_cache_hold_lock(int ms) {
  std::lock_guard<std::mutex> guard(cache().mu);
  std::this_thread::sleep_for(std::chrono::milliseconds(ms));
}

// hits, misses, cached bytes, peak cached bytes
void torchhand_tensor_cache_stats(std::int64_t* out) {
  std::lock_guard<std::mutex> guard(cache().mu);
  out[0] = cache().hits;
  out[1] = cache().misses;
  out[2] = static_cast<std::int64_t>(cache().cached);
  out[3] = static_cast<std::int64_t>(cache().peak);
}
}

// A fixed-size single-producer single-consumer ring of CAN frames: the CAN interrupt pushes,
// the main loop pops (or the other way round for a TX backlog). No heap, no locks; the index
// updates are release/acquire so a popped frame is always complete.
#pragma once

#include <atomic>
#include <cstdint>

#include <linkfuse/protocol/protocol.hpp>

namespace linkfuse::app {

template <unsigned kCapacity>
class CanRing {
  static_assert(kCapacity >= 2 && (kCapacity & (kCapacity - 1)) == 0, "capacity: a power of two");

 public:
  // False (and the frame counted as lost) when full.
  bool push(const proto::CanFrame& f) {
    const std::uint32_t head = head_.load(std::memory_order_relaxed);
    if (head - tail_.load(std::memory_order_acquire) >= kCapacity) {
      lost_.store(lost_.load(std::memory_order_relaxed) + 1, std::memory_order_relaxed);
      return false;
    }
    buf_[head & (kCapacity - 1)] = f;
    head_.store(head + 1, std::memory_order_release);
    return true;
  }
  bool peek(proto::CanFrame& f) const {
    const std::uint32_t tail = tail_.load(std::memory_order_relaxed);
    if (head_.load(std::memory_order_acquire) == tail) return false;
    f = buf_[tail & (kCapacity - 1)];
    return true;
  }
  void drop() {
    const std::uint32_t tail = tail_.load(std::memory_order_relaxed);
    if (head_.load(std::memory_order_acquire) != tail) tail_.store(tail + 1, std::memory_order_release);
  }
  bool pop(proto::CanFrame& f) {
    if (!peek(f)) return false;
    drop();
    return true;
  }
  bool empty() const { return head_.load(std::memory_order_acquire) == tail_.load(std::memory_order_acquire); }
  std::uint32_t size() const { return head_.load(std::memory_order_acquire) - tail_.load(std::memory_order_acquire); }
  std::uint32_t lost() const { return lost_.load(std::memory_order_relaxed); }

 private:
  proto::CanFrame buf_[kCapacity];
  std::atomic<std::uint32_t> head_{0}, tail_{0}, lost_{0};
};

}  // namespace linkfuse::app

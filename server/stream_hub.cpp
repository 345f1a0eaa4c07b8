#include "server/stream_hub.hpp"

#include <algorithm>

namespace selftune {

class StreamHub::Client final : public EventSource, public std::enable_shared_from_this<Client> {
 public:
  Client(std::weak_ptr<List> list, std::size_t max_queued)
      : list_(std::move(list)), max_queued_(max_queued), bound_(max_queued) {}

  bool take(std::vector<Event>& out) override {
    std::lock_guard lock(mutex_);
    if (dropped_ || closed_) return false;
    out.insert(out.end(), queue_.begin(), queue_.end());
    queue_.clear();
    bound_ = max_queued_;  // a backlog, once taken, no longer widens it
    queued_bytes_ = 0;
    return true;
  }

  void set_wake(std::function<void()> wake) override {
    bool pending = false;
    {
      std::lock_guard lock(mutex_);
      wake_ = std::move(wake);
      pending = !queue_.empty();
    }
    if (pending) notify();
  }

  void closed(bool stalled) override {
    {
      std::lock_guard lock(mutex_);
      wake_ = nullptr;
      if (dropped_) stalled = false;  // already counted when dropped
      closed_ = true;
    }
    if (auto list = list_.lock()) {
      std::lock_guard lock(list->mutex);
      std::erase_if(list->clients, [this](const auto& c) { return c.get() == this; });
      if (stalled) ++list->dropped_total;
    }
  }

  /// True when this push dropped the client: it had fallen too far behind.
  bool push(const Event& event) {
    bool dropped_now = false;
    {
      std::lock_guard lock(mutex_);
      if (dropped_ || closed_) return false;
      // Bounded in events and in bytes: a fast-forwarding loop's batches are megabytes each.
      const std::size_t bytes = event->json.size();
      if (queue_.size() >= bound_ || queued_bytes_ + bytes > kMaxQueuedBytes) {
        dropped_ = dropped_now = true;
        queue_.clear();
      } else {
        queue_.push_back(event);
        queued_bytes_ += bytes;
      }
    }
    notify();
    return dropped_now;
  }

  void end() {
    {
      std::lock_guard lock(mutex_);
      closed_ = true;
    }
    notify();
  }

  void prime(Event hello) { queue_.push_back(std::move(hello)); }  // before it is shared

  /// After the first queued event (the hello); not counted against the queue's bound.
  void insert_after_hello(std::vector<Event> events) {
    {
      std::lock_guard lock(mutex_);
      if (dropped_ || closed_) return;
      const auto at = queue_.empty() ? queue_.end() : queue_.begin() + 1;
      queue_.insert(at, std::make_move_iterator(events.begin()), std::make_move_iterator(events.end()));
      bound_ += events.size();
    }
    notify();
  }

 private:
  void notify() {
    std::function<void()> wake;
    {
      std::lock_guard lock(mutex_);
      wake = wake_;
    }
    if (wake) wake();
  }

  std::weak_ptr<List> list_;
  const std::size_t max_queued_;
  std::mutex mutex_;
  std::size_t bound_;  ///< max_queued_, plus the backlog while it is queued
  std::size_t queued_bytes_ = 0;  ///< of the broadcasts queued (the backlog not counted)
  static constexpr std::size_t kMaxQueuedBytes = 32u << 20;
  std::deque<Event> queue_;
  std::function<void()> wake_;
  bool dropped_ = false;
  bool closed_ = false;
};

StreamHub::StreamHub(std::size_t max_clients, std::size_t max_queued_events)
    : max_clients_(max_clients), max_queued_(max_queued_events) {}

std::shared_ptr<EventSource> StreamHub::connect(Event hello) {
  auto client = std::make_shared<Client>(list_, max_queued_);
  client->prime(std::move(hello));
  std::lock_guard lock(list_->mutex);
  if (list_->shut_down || list_->clients.size() >= max_clients_) return nullptr;
  list_->clients.push_back(client);
  return client;
}

std::shared_ptr<EventSource> StreamHub::connect(const std::function<Event()>& make_hello,
                                              std::chrono::milliseconds max_age) {
  const auto now = std::chrono::steady_clock::now();
  Event hello;
  {
    std::lock_guard lock(list_->mutex);
    if (list_->hello && now - list_->hello_built < max_age) hello = list_->hello;
  }
  if (!hello) {
    hello = make_hello();  // with no lock held: it reads the other parts
    std::lock_guard lock(list_->mutex);
    list_->hello = hello;
    list_->hello_built = now;
  }
  return connect(std::move(hello));
}

std::shared_ptr<EventSource> StreamHub::connect(const std::function<Event()>& make_hello,
                                              std::chrono::milliseconds max_age,
                                              const std::function<std::vector<Event>()>& backlog) {
  auto source = connect(make_hello, max_age);
  if (source) std::static_pointer_cast<Client>(source)->insert_after_hello(backlog());
  return source;
}

void StreamHub::broadcast(const Event& event) {
  std::vector<std::shared_ptr<Client>> clients;
  {
    std::lock_guard lock(list_->mutex);
    clients = list_->clients;
  }
  std::size_t dropped = 0;
  for (const auto& client : clients) {
    if (client->push(event)) ++dropped;
  }
  if (dropped > 0) {
    std::lock_guard lock(list_->mutex);
    list_->dropped_total += dropped;
  }
}

void StreamHub::shutdown() {
  std::vector<std::shared_ptr<Client>> clients;
  {
    std::lock_guard lock(list_->mutex);
    list_->shut_down = true;
    clients = list_->clients;
  }
  for (const auto& client : clients) client->end();
}

std::size_t StreamHub::clients() const {
  std::lock_guard lock(list_->mutex);
  return list_->clients.size();
}

std::size_t StreamHub::dropped_total() const {
  std::lock_guard lock(list_->mutex);
  return list_->dropped_total;
}

}  // namespace selftune
